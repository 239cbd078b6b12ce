//! The one-line status of a live run on stderr: composed from small values (pure, tested), cut
//! to the terminal's width and redrawn in place, and only when its text changes.
//!
//! A line longer than the terminal wraps, and a carriage return rewinds only its last row: a
//! 250-character line on a 160-column pane printed a new line every tick. So the text is cut to
//! one column less than the width ([`console::truncate_str`], which counts display columns, not
//! bytes), the most important part first (link, the value and what it waits for, the estimate,
//! then the stream rates), and nothing is printed while the text is the same (after the link is
//! lost the line no longer repeats until Ctrl-C).

use std::time::{Duration, Instant};

use crate::link::events::LinkPhase;
use crate::link::streams::{RateClock, StreamStatus};
use crate::link::write_guard::{Recommendation, WaitReason};

/// Shortest time between two redraws (a text that changes every tick would flicker).
pub const MIN_REDRAW: Duration = Duration::from_millis(500);
/// Width assumed when the terminal does not say.
pub const DEFAULT_WIDTH: usize = 80;

/// What the flight status line shows.
#[derive(Debug, Clone)]
pub struct FlightStatus<'a> {
    /// Searching, connected or lost.
    pub phase: LinkPhase,
    /// Frames refused by signing (a lost link with refused frames is a wrong key).
    pub frames_refused: u64,
    /// What a link too slow for the streams allows ([`crate::link::capacity`]), when it is.
    pub link: Option<String>,
    /// The recommendation, if one stands.
    pub recommendation: Option<&'a Recommendation>,
    /// Why the write waits, if it does.
    pub waiting: Option<&'a WaitReason>,
    /// Ŝ_v and σ per body axis (m²/s³), once estimated.
    pub s_v: Option<[(f64, f64); 3]>,
    /// The streams and their measured rates.
    pub rates: &'a [StreamStatus],
}

/// The flight status text, uncut: `connected | EK3_ACC_P_NSE 0.476 ±2.1 % | waiting for: disarm |
/// Ŝ_v x 6.1e-4±4% y … | RAW_IMU 100/100 Hz …`.
pub fn compose_flight(s: &FlightStatus<'_>) -> String {
    let phase = match s.phase {
        LinkPhase::Searching => "searching",
        LinkPhase::Connected => "connected",
        LinkPhase::Lost if s.frames_refused > 0 => "lost (frames refused by signing)",
        LinkPhase::Lost => "lost",
    };
    let mut parts = vec![phase.to_string()];
    parts.extend(s.link.clone());
    if let Some(r) = s.recommendation {
        parts.push(format!("{} {:.3} ±{:.1} %", r.name, r.value, 100.0 * r.rel_std));
    }
    match s.waiting {
        Some(w) => parts.push(w.to_string()),
        None if s.recommendation.is_some() => parts.push("ready to write".into()),
        None => {}
    }
    parts.push(match s.s_v {
        Some(v) => {
            let axes: Vec<String> = ["x", "y", "z"]
                .iter()
                .zip(v)
                .map(|(a, (s, sd))| format!("{a} {s:.1e}±{:.0}%", 100.0 * sd / s))
                .collect();
            format!("Ŝ_v {}", axes.join(" "))
        }
        None => "Ŝ_v -".to_string(),
    });
    for r in s.rates {
        let measured = r.measured_hz.map_or("-".to_string(), |hz| format!("{hz:.0}"));
        let clock = if r.clock == RateClock::Wall { " wall" } else { "" };
        parts.push(format!(
            "{} {measured}/{:.0} Hz{clock}",
            r.measured_message, r.requested_hz
        ));
    }
    parts.join(" | ")
}

/// `text` cut to fit `width` columns without wrapping (one column is left for the cursor).
pub fn fit(text: &str, width: usize) -> String {
    console::truncate_str(text, width.saturating_sub(1).max(8), "…").into_owned()
}

/// The status line on stderr (only when it is a terminal; the caller decides).
#[derive(Debug, Default)]
pub struct StatusLine {
    drawn: bool,
    last_text: Option<String>,
    last_draw: Option<Instant>,
}

impl StatusLine {
    /// Removes the line (before other output).
    pub fn clear(&mut self) {
        if self.drawn {
            eprint!("\r\x1b[2K");
            self.drawn = false;
            self.last_text = None;
        }
    }

    /// Draws `text`, cut to the terminal's width, unless it is what is shown already or the
    /// last redraw was less than [`MIN_REDRAW`] ago.
    pub fn draw(&mut self, text: &str) {
        let width = console::Term::stderr()
            .size_checked()
            .map_or(DEFAULT_WIDTH, |(_, cols)| usize::from(cols));
        let fitted = fit(text, width);
        if self.last_text.as_deref() == Some(fitted.as_str())
            || self.last_draw.is_some_and(|t| t.elapsed() < MIN_REDRAW)
        {
            return;
        }
        eprint!("\r\x1b[2K{fitted}");
        self.drawn = true;
        self.last_text = Some(fitted);
        self.last_draw = Some(Instant::now());
    }

    /// `--at-rest`: duration and S_v ± σ so far.
    pub fn draw_at_rest(&mut self, p: &crate::at_rest::AtRestProgress) {
        let estimate = match (p.s_v, p.s_v_std) {
            (Some(v), Some(sd)) => ["x", "y", "z"]
                .iter()
                .enumerate()
                .map(|(j, a)| format!("{a} {:.2e}±{:.0}%", v[j], 100.0 * sd[j] / v[j]))
                .collect::<Vec<_>>()
                .join(" "),
            _ => "-".into(),
        };
        self.draw(&format!("at rest {:.0} s | S_v {estimate}", p.duration_s));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::streams::{RequestMethod, RequestState};

    fn rate(name: &'static str, hz: f64, clock: RateClock) -> StreamStatus {
        StreamStatus {
            message: name,
            measured_message: name,
            requested_hz: hz,
            measured_hz: Some(hz),
            clock,
            method: RequestMethod::SetMessageInterval,
            state: RequestState::Accepted,
            result: None,
            rerequests: 0,
            rerequest_interval_s: None,
        }
    }

    #[test]
    fn the_value_and_its_wait_come_first_and_a_wall_rate_says_so() {
        let r = Recommendation::test_value(0.476);
        let rates = [
            rate("RAW_IMU", 100.0, RateClock::Vehicle),
            rate("EXTENDED_SYS_STATE", 2.0, RateClock::Wall),
        ];
        let w = WaitReason::NotConverged {
            rel_std: 0.06,
            limit: 0.05,
        };
        let text = compose_flight(&FlightStatus {
            phase: LinkPhase::Connected,
            frames_refused: 0,
            link: None,
            recommendation: Some(&r),
            waiting: Some(&w),
            s_v: Some([(6.1e-4, 2.4e-5); 3]),
            rates: &rates,
        });
        assert!(
            text.starts_with("connected | EK3_ACC_P_NSE 0.476 ±2.5 % | waiting for: convergence (±6.0 % of ±5.0 %)"),
            "{text}"
        );
        assert!(
            text.contains("RAW_IMU 100/100 Hz |") && text.ends_with("EXTENDED_SYS_STATE 2/2 Hz wall"),
            "{text}"
        );
    }

    #[test]
    fn a_long_line_is_cut_to_the_width_in_columns_not_bytes() {
        let text = "connected | Ŝ_v x 6.1e-4±4% y 6.1e-4±4% z 2.0e-4±9% | ".repeat(8);
        for width in [40, 80, 160] {
            let cut = fit(&text, width);
            assert!(console::measure_text_width(&cut) < width, "{width}: {cut}");
            assert!(cut.ends_with('…'));
        }
        assert_eq!(fit("short", 80), "short");
    }
}
