//! How the recommendation stood over a run: ticks, since when, withdrawals and why.

use serde::Serialize;

/// How the pipeline's recommendation stood over a run: the verdict is re-judged at every tick on
/// all data so far, so a recommendation can come, go (a diagnostic refuses) and come back.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RecommendationHistory {
    /// Ticks on which the pipeline recommended a value.
    pub ticks: u64,
    /// When the first recommendation came (s since the run started).
    pub first_s: Option<f64>,
    /// Since when the recommendation in force at the end has stood without a break (s since the
    /// run started); `None` when there is none at the end.
    pub recommended_since_s: Option<f64>,
    /// Times a recommendation was withdrawn (the verdict refused, or the estimate's σ grew).
    pub withdrawals: u32,
    /// The verdict's reasons and the summary's warnings at the last withdrawal.
    pub last_withdrawal_reasons: Vec<String>,
    /// Ticks without a recommendation once an estimate existed, per kind of reason (see
    /// [`reason_kind`]; at most [`MAX_REASON_KINDS`] kinds, the rest under "other").
    pub refused_ticks: std::collections::BTreeMap<String, u64>,
}

/// Kinds of reasons [`RecommendationHistory::refused_ticks`] keeps apart.
pub const MAX_REASON_KINDS: usize = 32;

impl RecommendationHistory {
    /// One tick at `t_s` with an estimate: a recommendation stands or not; `reasons` (asked only
    /// when there is none) say why not.
    pub fn observe(&mut self, t_s: f64, recommended: bool, reasons: impl FnOnce() -> Vec<String>) {
        if recommended {
            self.ticks += 1;
            if self.recommended_since_s.is_none() {
                self.first_s.get_or_insert(t_s);
                self.recommended_since_s = Some(t_s);
            }
            return;
        }
        let reasons = reasons();
        for reason in &reasons {
            let kind = reason_kind(reason);
            let key = if self.refused_ticks.len() < MAX_REASON_KINDS || self.refused_ticks.contains_key(&kind) {
                kind
            } else {
                "other".to_string()
            };
            *self.refused_ticks.entry(key).or_default() += 1;
        }
        if self.recommended_since_s.take().is_some() {
            self.withdrawals += 1;
            self.last_withdrawal_reasons = reasons;
        }
    }
}

/// A reason without its measurements, so that ticks group by kind: the text up to its first
/// colon with every number in it written `#` ("S_v,x is uncertain (±# % at #σ)"); digits inside
/// a name (EK3_ACC_P_NSE) stay.
pub fn reason_kind(reason: &str) -> String {
    let head = reason.split(':').next().unwrap_or(reason);
    let mut kind = String::with_capacity(head.len());
    let mut prev: Option<char> = None;
    for c in head.chars() {
        let in_number = c.is_ascii_digit() || (c == '.' && prev == Some('#'));
        let starts_number = c.is_ascii_digit() && !prev.is_some_and(|p| p.is_alphanumeric() || p == '_');
        if in_number && (starts_number || prev == Some('#')) {
            if prev != Some('#') {
                kind.push('#');
            }
            prev = Some('#');
            continue;
        }
        kind.push(c);
        prev = Some(c);
    }
    kind
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reason_kinds_drop_the_numbers_but_keep_names() {
        assert_eq!(
            reason_kind("S_v,x is uncertain (±102 % at 1σ): record longer"),
            "S_v,x is uncertain (±# % at #σ)"
        );
        assert_eq!(
            reason_kind("EK3_ACC_P_NSE would be 1.036 m/s², outside its range: check"),
            "EK3_ACC_P_NSE would be # m/s², outside its range"
        );
        assert_eq!(reason_kind("no colon here"), "no colon here");
    }

    #[test]
    fn recommendation_history_tracks_since_when_it_stands_and_why_it_went() {
        let mut h = RecommendationHistory::default();
        let never = || -> Vec<String> { panic!("reasons asked while recommended") };
        h.observe(0.1, false, || vec!["too uncertain: 40 %".to_string()]);
        assert_eq!((h.ticks, h.first_s, h.withdrawals), (0, None, 0));
        assert_eq!(h.refused_ticks["too uncertain"], 1);
        h.observe(0.2, true, never);
        h.observe(0.3, true, never);
        assert_eq!((h.ticks, h.first_s, h.recommended_since_s), (2, Some(0.2), Some(0.2)));
        h.observe(0.4, false, || vec!["the verdict refused".to_string()]);
        assert_eq!(h.recommended_since_s, None);
        assert_eq!(h.withdrawals, 1);
        assert_eq!(h.last_withdrawal_reasons, ["the verdict refused"]);
        h.observe(0.5, false, || vec!["the verdict refused".to_string()]);
        assert_eq!(h.refused_ticks["the verdict refused"], 2);
        h.observe(0.6, true, never);
        assert_eq!((h.ticks, h.first_s, h.recommended_since_s), (3, Some(0.2), Some(0.6)));
        assert_eq!(h.withdrawals, 1);
    }
}
