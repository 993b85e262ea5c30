//! Order statistics of per-call timings.

/// Nearest-rank percentile (`q` in [0, 1]) of `samples`, which must be sorted ascending.
pub fn percentile_sorted(samples: &[u64], q: f64) -> Option<u64> {
    if samples.is_empty() {
        return None;
    }
    let rank = (q.clamp(0.0, 1.0) * samples.len() as f64).ceil() as usize;
    Some(samples[rank.saturating_sub(1).min(samples.len() - 1)])
}

/// p50, p99 and max of nanosecond timings, in microseconds.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LatencySummary {
    pub p50_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl LatencySummary {
    pub fn from_nanos(samples: &mut [u64]) -> Option<Self> {
        samples.sort_unstable();
        let us = |q| percentile_sorted(samples, q).map(|ns| ns as f64 / 1e3);
        Some(LatencySummary { p50_us: us(0.5)?, p99_us: us(0.99)?, max_us: us(1.0)? })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank() {
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(percentile_sorted(&v, 0.5), Some(50));
        assert_eq!(percentile_sorted(&v, 0.99), Some(99));
        assert_eq!(percentile_sorted(&v, 1.0), Some(100));
        assert_eq!(percentile_sorted(&v, 0.0), Some(1));
        assert_eq!(percentile_sorted(&[7], 0.99), Some(7));
        assert_eq!(percentile_sorted(&[], 0.5), None);
    }

    #[test]
    fn summary_in_microseconds() {
        let mut v = vec![3000, 1000, 2000];
        let s = LatencySummary::from_nanos(&mut v).unwrap();
        assert_eq!((s.p50_us, s.p99_us, s.max_us), (2.0, 3.0, 3.0));
    }
}
