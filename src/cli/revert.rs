//! `vrwcal revert`: restores every parameter value `vrwcal run` saved before its first write,
//! with the same confirmation as a write; exits non-zero (6) if any restore is not confirmed.

use std::sync::Arc;

use anyhow::Context;

use crate::cli::Exit;
use crate::cli::run::{
    EXIT_CODES_HELP, EXIT_NOT_RESTORED, LinkArgs, bad_args, ctrl_c, link_runtime, open_link, run_error,
};
use crate::link::driver::{self, RevertOptions};
use crate::link::state_file::{self, RevertConfig};

/// Arguments of `vrwcal revert`.
#[derive(Debug, clap::Args)]
#[command(after_help = EXIT_CODES_HELP)]
pub struct Args {
    /// The link.
    #[command(flatten)]
    pub link: LinkArgs,
    /// Print the report as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Runs `vrwcal revert`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let link = args.link.check()?;
    let path = args.link.state_path()?;
    let saved = state_file::load(&path)
        .with_context(|| format!("state file {}", path.display()))
        .map_err(bad_args)?;
    let options = RevertOptions {
        config: RevertConfig {
            target: link.target,
            ..RevertConfig::default()
        },
        saved,
        state_file: path,
        connect_timeout: link.connect_timeout,
    };
    let runtime = link_runtime()?;
    let report = runtime.block_on(async {
        let l = Arc::new(open_link(&link).await?);
        driver::revert(l, ctrl_c(), options).await.map_err(run_error)
    })?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        if report.restores.is_empty() {
            println!("nothing saved for this vehicle");
        }
        for r in &report.restores {
            let outcome = if r.confirmed {
                "confirmed".to_string()
            } else {
                format!("NOT confirmed: {:?}", r.why_not)
            };
            println!("restore  {} = {:.4}, {} tries, {outcome}", r.name, r.new, r.tries);
        }
    }
    if report.all_confirmed {
        Ok(())
    } else {
        Err(Exit::new(
            EXIT_NOT_RESTORED,
            anyhow::anyhow!("not every saved value was restored and confirmed"),
        )
        .into())
    }
}
