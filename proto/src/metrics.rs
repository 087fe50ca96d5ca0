//! The paper's force-tracking metrics (Table III).
//!
//! Over the window t_i = t0 + start to t_f = t0 + end, with e_f = f_d − f:
//! M = max |e_f|, μ = (1/T)∫|e_f|dt, σ = √((1/T)∫(|e_f| − μ)²dt). The trace is sampled
//! uniformly at the control rate (the force held between sensor samples), so the
//! integrals are means over the samples in the window.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub max_abs_error_n: f64,
    pub mean_abs_error_n: f64,
    pub std_abs_error_n: f64,
    /// Time out of contact inside the window, s.
    pub contact_lost_s: f64,
}

/// Accumulates |e_f| samples and out-of-contact time.
#[derive(Debug, Clone, Default)]
pub struct MetricsAccumulator {
    abs_errors: Vec<f64>,
    lost_samples: usize,
    dt: f64,
}

impl MetricsAccumulator {
    pub fn new(dt: f64, capacity: usize) -> Self {
        MetricsAccumulator {
            abs_errors: Vec::with_capacity(capacity),
            lost_samples: 0,
            dt,
        }
    }

    pub fn push(&mut self, desired_n: f64, force_n: f64, out_of_contact: bool) {
        self.abs_errors.push((desired_n - force_n).abs());
        if out_of_contact {
            self.lost_samples += 1;
        }
    }

    pub fn len(&self) -> usize {
        self.abs_errors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.abs_errors.is_empty()
    }

    pub fn finish(&self) -> Option<Metrics> {
        if self.abs_errors.is_empty() {
            return None;
        }
        let n = self.abs_errors.len() as f64;
        let mean = self.abs_errors.iter().sum::<f64>() / n;
        let var = self.abs_errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n;
        Some(Metrics {
            max_abs_error_n: self.abs_errors.iter().copied().fold(0.0, f64::max),
            mean_abs_error_n: mean,
            std_abs_error_n: var.sqrt(),
            contact_lost_s: self.lost_samples as f64 * self.dt,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_of_a_known_signal() {
        // |e| alternates 0 and 2: μ = 1, σ = 1, M = 2.
        let mut m = MetricsAccumulator::new(0.01, 4);
        for i in 0..1000 {
            let f = if i % 2 == 0 { 1.0 } else { 3.0 };
            m.push(1.0, f, i < 10);
        }
        let r = m.finish().expect("samples");
        assert_eq!(r.max_abs_error_n, 2.0);
        assert!((r.mean_abs_error_n - 1.0).abs() < 1e-12);
        assert!((r.std_abs_error_n - 1.0).abs() < 1e-12);
        assert!((r.contact_lost_s - 0.1).abs() < 1e-12);
        assert!(MetricsAccumulator::new(0.01, 0).finish().is_none());
    }
}
