//! Axis ticks on 1-2-5 steps (0.01, 0.02, 0.05, 0.1, …), labelled with the decimals the step
//! needs, as a reader of a plot expects: never 0.5658 or 37.2193.

/// Ticks covering `[lo, hi]` on the smallest 1-2-5 step (1, 2 or 5 × 10^k) that gives at most
/// `max_intervals` intervals; the first tick is at or below `lo`, the last at or above `hi`.
/// Returns the ticks and the step.
pub fn nice(lo: f64, hi: f64, max_intervals: usize) -> (Vec<f64>, f64) {
    let (lo, hi) = if lo.is_finite() && hi.is_finite() { (lo.min(hi), lo.max(hi)) } else { (0.0, 1.0) };
    let hi = if hi > lo { hi } else { lo + if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 } };
    let raw = (hi - lo) / max_intervals.max(1) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step =
        [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * magnitude).find(|s| *s >= raw * (1.0 - 1e-9)).expect("10× covers");
    // The tolerance keeps a bound that is a tick up to rounding (0.6 / 0.2) a tick.
    let first = (lo / step + 1e-9).floor();
    let last = (hi / step - 1e-9).ceil();
    let decimals = decimals(step);
    let ticks = (0..=(last - first) as i64).map(|i| round_to((first + i as f64) * step, decimals)).collect();
    (ticks, step)
}

/// The decimals a label on `step` needs: 0 for 1 and more, 1 for 0.1, 0.2, 0.5, 2 for 0.05, …
pub fn decimals(step: f64) -> usize {
    (-step.log10().floor()).max(0.0) as usize
}

/// `v` as a tick label on `step`.
pub fn label(v: f64, step: f64) -> String {
    let text = format!("{:.*}", decimals(step), v);
    // No "-0.00".
    if text.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
        text.trim_start_matches('-').to_string()
    } else {
        text
    }
}

fn round_to(v: f64, decimals: usize) -> f64 {
    let f = 10f64.powi(decimals as i32);
    (v * f).round() / f
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_on_1_2_5_steps_and_cover_the_range() {
        assert_eq!(nice(0.0, 1.0, 5), (vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0], 0.2));
        let (t, step) = nice(0.0312, 0.0566, 5);
        assert_eq!(step, 0.01, "0.005 would give 6 intervals");
        assert_eq!(t.first(), Some(&0.03));
        assert_eq!(t.last(), Some(&0.06));
        assert_eq!(nice(1.0, 60.0, 6), (vec![0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0], 10.0));
        assert_eq!(nice(37.2193, 37.2193, 4).1, 1.0, "a flat series gets a range around it");
        for (lo, hi) in [(0.001, 0.0037), (12.0, 97.0), (-3.0, 2.0), (0.5658, 37.2193)] {
            let (t, step) = nice(lo, hi, 5);
            let m = step / 10f64.powf(step.log10().floor());
            assert!([1.0, 2.0, 5.0].iter().any(|x| (x - m).abs() < 1e-9), "{step}");
            assert!(t[0] <= lo && *t.last().unwrap() >= hi && t.len() <= 7, "{lo} {hi}: {t:?}");
        }
    }

    #[test]
    fn labels_have_the_decimals_of_their_step() {
        assert_eq!(label(0.05, 0.01), "0.05");
        assert_eq!(label(0.1, 0.05), "0.10");
        assert_eq!(label(40.0, 10.0), "40");
        assert_eq!(label(-0.000001, 0.1), "0.0");
    }
}
