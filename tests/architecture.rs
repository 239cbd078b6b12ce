//! The floors of ARCHITECTURE.md, enforced: every `crate::` path in a module of `src/` names a
//! module on a lower floor (or its own), so the import graph has no circle and nothing runs back
//! up. A new top-level module must be given a floor here.

use std::collections::BTreeMap;
use std::path::Path;

/// Floor of every top-level module: a module may use only modules on lower floors.
const FLOORS: &[(&str, u32)] = &[
    ("units", 0),
    ("model", 0),
    ("params", 0),
    ("tlog", 0),
    ("plot", 0),
    ("kalman", 1),
    ("sensitivity", 1),
    ("ingest", 1),
    ("estimators", 2),
    ("crlb", 2),
    ("diagnostics", 3),
    ("config", 3),
    ("allan", 4),
    ("sim", 4),
    ("report", 4),
    ("csvio", 5),
    ("imu_noise", 5),
    ("pipeline", 5),
    ("monte_carlo", 5),
    ("at_rest", 6),
    ("replay", 6),
    ("logs", 7),
    ("link", 8),
    ("cli", 9),
];

/// Every `crate::name` in `text` outside `//` comments.
fn crate_paths(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("crate::") {
            let after = &rest[i + "crate::".len()..];
            let name: String = after
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if !name.is_empty() {
                out.push(name);
            }
            rest = after;
        }
    }
    out
}

fn visit(dir: &Path, files: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("src/ is readable") {
        let path = entry.expect("a directory entry").path();
        if path.is_dir() {
            visit(&path, files);
        } else if path.extension().is_some_and(|e| e == "rs") {
            files.push(path);
        }
    }
}

#[test]
fn every_module_uses_only_lower_floors() {
    let floors: BTreeMap<&str, u32> = FLOORS.iter().copied().collect();
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    visit(&src, &mut files);
    let mut checked = 0;
    let mut violations = Vec::new();
    for file in files {
        let rel = file.strip_prefix(&src).expect("under src/");
        let first = rel
            .components()
            .next()
            .expect("a path")
            .as_os_str()
            .to_string_lossy()
            .to_string();
        let module = first.trim_end_matches(".rs").to_string();
        if module == "lib" || module == "main" || module == "bin" {
            continue;
        }
        let Some(&floor) = floors.get(module.as_str()) else {
            violations.push(format!(
                "{}: module `{module}` has no floor in tests/architecture.rs",
                rel.display()
            ));
            continue;
        };
        let text = std::fs::read_to_string(&file).expect("a source file is readable");
        for used in crate_paths(&text) {
            if used == module {
                continue;
            }
            match floors.get(used.as_str()) {
                Some(&f) if f < floor => {}
                Some(&f) => violations.push(format!(
                    "{}: `{module}` (floor {floor}) uses `crate::{used}` (floor {f})",
                    rel.display()
                )),
                None => violations.push(format!("{}: `crate::{used}` is not a known module", rel.display())),
            }
        }
        checked += 1;
    }
    assert!(
        checked > 50,
        "only {checked} files checked: is src/ where it should be?"
    );
    assert!(
        violations.is_empty(),
        "imports that run up or sideways:\n{}",
        violations.join("\n")
    );
}

#[test]
fn the_scanner_finds_paths_and_skips_comments() {
    let paths = crate_paths("use crate::ingest::event::Event; // crate::link\nlet x = crate::units::G;");
    assert_eq!(paths, ["ingest", "units"]);
}
