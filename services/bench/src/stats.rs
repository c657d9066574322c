//! Order statistics of timing samples, and the numbers' JSON conventions.

use serde::{Deserialize, Deserializer, Serialize};

/// Summary of a set of durations [ns].
#[derive(Debug, Clone, Copy, Default)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub median: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Summary {
    /// Sorts `v` in place. An empty set gives zeros.
    pub fn of(v: &mut [f64]) -> Summary {
        if v.is_empty() {
            return Summary::default();
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let n = v.len();
        Summary {
            n,
            mean: v.iter().sum::<f64>() / n as f64,
            median: quantile(v, 0.5),
            p99: quantile(v, 0.99),
            p999: quantile(v, 0.999),
            max: v[n - 1],
        }
    }

    pub fn of_u64(v: &[u64]) -> Summary {
        let mut f: Vec<f64> = v.iter().map(|&x| x as f64).collect();
        Summary::of(&mut f)
    }

    /// Its JSON form, to 0.1 ns.
    pub fn distribution(&self) -> Distribution {
        Distribution {
            n: self.n,
            mean_ns: round1(self.mean),
            median_ns: round1(self.median),
            p99_ns: round1(self.p99),
            p999_ns: round1(self.p999),
            max_ns: round1(self.max),
        }
    }
}

/// A [`Summary`] as the figures record it [ns, to 0.1 ns].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Distribution {
    pub n: usize,
    pub mean_ns: f64,
    pub median_ns: f64,
    pub p99_ns: f64,
    pub p999_ns: f64,
    pub max_ns: f64,
}

impl Distribution {
    /// The distribution of durations [ns].
    pub fn of_ns(v: &[u64]) -> Distribution {
        Summary::of_u64(v).distribution()
    }
}

/// Nearest-rank quantile of sorted data.
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

pub fn round1(x: f64) -> f64 {
    (x * 10.0).round() / 10.0
}

pub fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// Deserializes a number, or `null` as NaN: serde_json writes NaN and the
/// infinities as `null`, so a figure that could not be computed (no job
/// done, a ratio over zero) reads back as not a number instead of failing.
pub fn or_nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// a / b, `None` when b is zero or either is not finite.
pub fn ratio(a: f64, b: f64) -> Option<f64> {
    let r = a / b;
    (b != 0.0 && r.is_finite()).then_some(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_of_one_to_hundred() {
        let mut v: Vec<f64> = (1..=100).map(f64::from).collect();
        let s = Summary::of(&mut v);
        assert_eq!((s.median, s.p99, s.max), (50.0, 99.0, 100.0));
        assert_eq!(s.mean, 50.5);
        assert_eq!(Summary::of(&mut []).n, 0);
        assert_eq!(ratio(1.0, 0.0), None);
    }

    #[test]
    fn null_reads_back_as_nan() {
        #[derive(Serialize, Deserialize)]
        struct X {
            #[serde(deserialize_with = "or_nan")]
            x: f64,
        }
        let s = serde_json::to_string(&X { x: f64::INFINITY }).unwrap();
        assert_eq!(s, r#"{"x":null}"#);
        let x: X = serde_json::from_str(&s).unwrap();
        assert!(x.x.is_nan());
        let x: X = serde_json::from_str(r#"{"x":2.5}"#).unwrap();
        assert_eq!(x.x, 2.5);
    }
}
