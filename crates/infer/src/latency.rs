//! Latency per frame, as `gaa-infer` reports it for robot users who budget it: the first frame
//! is the warm-up (weights moved to the device, buffers and, on a GPU, kernels built) and is
//! reported alone; the median and the 95th percentile are over the frames after it.

use std::time::Duration;

/// The latency of a sequence of completed frames.
#[derive(Clone, Debug, PartialEq)]
pub struct Latency {
    /// The first frame's time, warm-up included.
    pub first: Duration,
    /// Over the frames after the first: their count, median and 95th percentile (nearest rank).
    pub warm: Option<(usize, Duration, Duration)>,
}

impl Latency {
    /// The latency of frames that took `times` each, in order; `None` without frames.
    pub fn of(times: &[Duration]) -> Option<Self> {
        let (&first, rest) = times.split_first()?;
        let warm = (!rest.is_empty()).then(|| {
            let mut sorted = rest.to_vec();
            sorted.sort();
            let n = sorted.len();
            let median = if n % 2 == 1 { sorted[n / 2] } else { (sorted[n / 2 - 1] + sorted[n / 2]) / 2 };
            // Nearest rank: the smallest time that at least 95% of the frames do not exceed.
            let p95 = sorted[(n * 95).div_ceil(100).max(1) - 1];
            (n, median, p95)
        });
        Some(Self { first, warm })
    }

    /// E.g. `latency per frame: median 182 ms, p95 240 ms over 9 frames after the first (first 1,350 ms)`.
    pub fn describe(&self) -> String {
        let ms = |d: Duration| format!("{:.0} ms", d.as_secs_f64() * 1e3);
        match self.warm {
            Some((n, median, p95)) => format!(
                "latency per frame (completion, without file writes): median {}, p95 {} over {n} frame(s) \
                 after the first (first, with warm-up: {})",
                ms(median),
                ms(p95),
                ms(self.first)
            ),
            None => format!(
                "latency: {} for the one frame, warm-up included (a folder of frames gives the median and p95)",
                ms(self.first)
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_frame_is_the_warm_up_and_the_rest_give_median_and_p95() {
        let ms = Duration::from_millis;
        assert_eq!(Latency::of(&[]), None);
        let one = Latency::of(&[ms(900)]).unwrap();
        assert_eq!(one.warm, None);
        assert!(one.describe().contains("900 ms"), "{}", one.describe());
        // 900 ms warm-up, then 20 frames of 1..=20 ms (shuffled): median 10.5, p95 the 19th.
        let mut times = vec![ms(900)];
        times.extend((1..=20).rev().map(ms));
        let l = Latency::of(&times).unwrap();
        assert_eq!(l.warm, Some((20, Duration::from_micros(10_500), ms(19))));
        let odd = Latency::of(&[ms(900), ms(30), ms(10), ms(20)]).unwrap();
        assert_eq!(odd.warm, Some((3, ms(20), ms(30))));
        assert!(odd.describe().contains("median 20 ms, p95 30 ms over 3"), "{}", odd.describe());
    }
}
