//! Rolling latency percentiles for telemetry.

/// The last `capacity` samples of one latency, in milliseconds.
#[derive(Debug, Clone)]
pub struct LatencyWindow {
    samples: Vec<f64>,
    next: usize,
    capacity: usize,
    scratch: Vec<f64>,
}

impl LatencyWindow {
    pub fn new(capacity: usize) -> Self {
        LatencyWindow {
            samples: Vec::with_capacity(capacity),
            next: 0,
            capacity: capacity.max(1),
            scratch: Vec::with_capacity(capacity),
        }
    }

    /// Adds one latency in seconds (a non-finite or negative one is ignored).
    pub fn push_s(&mut self, latency_s: f64) {
        if !(latency_s.is_finite() && latency_s >= 0.0) {
            return;
        }
        let ms = latency_s * 1e3;
        if self.samples.len() < self.capacity {
            self.samples.push(ms);
        } else {
            self.samples[self.next] = ms;
        }
        self.next = (self.next + 1) % self.capacity;
    }

    /// [p50, p99] (nearest rank), `None` before the first sample.
    pub fn p50_p99(&mut self) -> Option<[f64; 2]> {
        if self.samples.is_empty() {
            return None;
        }
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.samples);
        self.scratch.sort_by(f64::total_cmp);
        let rank = |q: f64| {
            let n = self.scratch.len();
            let i = ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
            self.scratch[i]
        };
        Some([rank(0.5), rank(0.99)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_the_last_samples() {
        let mut w = LatencyWindow::new(100);
        assert_eq!(w.p50_p99(), None);
        for k in 1..=100 {
            w.push_s(f64::from(k) * 1e-3);
        }
        assert_eq!(w.p50_p99(), Some([50.0, 99.0]));
        // Older samples leave the window.
        for _ in 0..100 {
            w.push_s(0.5);
        }
        w.push_s(f64::NAN);
        w.push_s(-1.0);
        assert_eq!(w.p50_p99(), Some([500.0, 500.0]));
    }
}
