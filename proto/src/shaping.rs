//! Live operator input shaped to C⁴: a slider or a key sets a target force in steps; the
//! ground streams a signal that reaches it with four continuous derivatives, as the agent
//! requires (docs/control-law.md: f_d ∈ C⁴), and keeps z_f,d = ḟ_d + λ1·f_d > 0 (Theorem 1).
//!
//! The shaper is five equal first-order lags in series (time constant τ each; the signal
//! follows a step about 5τ late, 99 % there after about 12τ) driven by the target: f = x5 and, with xk' = (x(k−1) − xk)/τ, its derivatives are the binomial
//! differences of the states, f⁽ⁿ⁾ = Δⁿx/τⁿ, which do not involve the target below the
//! fifth: a step in the target is a jump in f⁽⁵⁾ only. Each step is integrated exactly
//! (the chain's matrix exponential in closed form), so the sample rate does not change the
//! signal. Every stage is an average of past targets, so all are ≥ 0 and
//! −ḟ = (x5 − x4)/τ ≤ f/τ: τ > 1/λ1 keeps z_f,d ≥ (λ1 − 1/τ)·f > 0 whenever f > 0, for any
//! targets in [0, max]. The shaper refuses a τ that does not. (At rest at exactly 0 N,
//! z_f,d = 0: releasing is the agent's `stop`, not a 0 N stream.)

use crate::Jet;

const STAGES: usize = 5;

/// Why a shaper cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShaperError {
    #[error("time constant {tau_s} s must exceed 1/lambda1 = {min_s} s, or a fall could make z_f,d <= 0")]
    TooFast { tau_s: f64, min_s: f64 },
    #[error("{0} must be finite and > 0")]
    NotPositive(&'static str),
}

/// The C⁴ shaper of a live target force.
#[derive(Debug, Clone, PartialEq)]
pub struct C4Shaper {
    tau_s: f64,
    max_force_n: f64,
    target_n: f64,
    /// Stage outputs x1..x5 (x5 = f).
    x: [f64; STAGES],
    /// Targets refused (out of range or not finite).
    pub rejected: u64,
}

impl C4Shaper {
    /// A shaper resting at `start_n`, for targets in [0, `max_force_n`].
    pub fn new(tau_s: f64, lambda1: f64, max_force_n: f64, start_n: f64) -> Result<Self, ShaperError> {
        for (name, v) in [("tau_s", tau_s), ("lambda1", lambda1), ("max_force_n", max_force_n)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(ShaperError::NotPositive(name));
            }
        }
        if tau_s * lambda1 <= 1.0 {
            return Err(ShaperError::TooFast {
                tau_s,
                min_s: 1.0 / lambda1,
            });
        }
        let start = start_n.clamp(0.0, max_force_n);
        Ok(C4Shaper {
            tau_s,
            max_force_n,
            target_n: start,
            x: [start; STAGES],
            rejected: 0,
        })
    }

    /// A shaper already moving with `jet` (f and four derivatives), heading for `target_n`:
    /// the stages are the ones whose differences are that jet, so the signal continues
    /// the one it takes over with four continuous derivatives (the agent's ramp-down
    /// starts from the stream it replaces), as long as those stages lie in [0, max]; a
    /// stage outside is clamped into it, so the stages stay in range and, as for a shaper
    /// at rest, the signal stays in [0, max] with z_f,d > 0 when τ > 1/λ1 (the jet is then
    /// not continued exactly). `None` for a jet or target that is not finite
    /// or not in [0, max].
    pub fn continuing(
        jet: &Jet,
        target_n: f64,
        tau_s: f64,
        lambda1: f64,
        max_force_n: f64,
    ) -> Result<Option<Self>, ShaperError> {
        let mut s = C4Shaper::new(tau_s, lambda1, max_force_n, 0.0)?;
        let [f, f1, f2, f3, f4] = jet.0;
        if !jet.0.iter().all(|v| v.is_finite()) || !(0.0..=max_force_n).contains(&f) || !s.set_target(target_n) {
            return Ok(None);
        }
        let t = tau_s;
        let x4 = f + t * f1;
        let x3 = t * t * f2 + 2.0 * x4 - f;
        let x2 = t * t * t * f3 + 3.0 * x3 - 3.0 * x4 + f;
        let x1 = t * t * t * t * f4 + 4.0 * x2 - 6.0 * x3 + 4.0 * x4 - f;
        // A steep jet can ask for stages outside [0, max] (a fast fall continued would
        // undershoot 0): those are clamped, giving up exactness for the guarantee below.
        s.x = [x1, x2, x3, x4, f].map(|x| x.clamp(0.0, max_force_n));
        Ok(Some(s))
    }

    /// Sets the target; a value outside [0, max] or not finite is refused and counted
    /// (the target stays). Returns whether it was taken.
    pub fn set_target(&mut self, target_n: f64) -> bool {
        if target_n.is_finite() && (0.0..=self.max_force_n).contains(&target_n) {
            self.target_n = target_n;
            true
        } else {
            self.rejected += 1;
            false
        }
    }

    pub fn tau_s(&self) -> f64 {
        self.tau_s
    }

    pub fn target_n(&self) -> f64 {
        self.target_n
    }

    /// Advances by `dt_s` (exactly, for a target held over the step) and returns the jet.
    pub fn step(&mut self, dt_s: f64) -> Jet {
        if dt_s.is_finite() && dt_s > 0.0 {
            // e = x − target obeys e' = (N − I)/τ · e (N: the shift to the next stage), so
            // e(h) = e^(−h/τ) · Σ_j (h/τ)^j / j! · N^j e(0).
            let a = dt_s / self.tau_s;
            let decay = (-a).exp();
            let e0: [f64; STAGES] = std::array::from_fn(|k| self.x[k] - self.target_n);
            let mut coeff = [0.0; STAGES];
            let mut c = 1.0;
            for (j, slot) in coeff.iter_mut().enumerate() {
                *slot = c;
                c *= a / (j as f64 + 1.0);
            }
            for k in 0..STAGES {
                let e: f64 = (0..=k).map(|j| coeff[j] * e0[k - j]).sum();
                self.x[k] = self.target_n + decay * e;
            }
        }
        self.jet()
    }

    /// f and its first four derivatives now.
    pub fn jet(&self) -> Jet {
        let x = &self.x;
        let t = self.tau_s;
        Jet([
            x[4],
            (x[3] - x[4]) / t,
            (x[2] - 2.0 * x[3] + x[4]) / (t * t),
            (x[1] - 3.0 * x[2] + 3.0 * x[3] - x[4]) / (t * t * t),
            (x[0] - 4.0 * x[1] + 6.0 * x[2] - 4.0 * x[3] + x[4]) / (t * t * t * t),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(shaper: &mut C4Shaper, steps: &[(f64, f64)], dt: f64) -> Vec<(f64, Jet)> {
        let mut out = Vec::new();
        let mut t = 0.0;
        for &(until, target) in steps {
            shaper.set_target(target);
            while t < until - 1e-12 {
                t += dt;
                out.push((t, shaper.step(dt)));
            }
        }
        out
    }

    #[test]
    fn derivatives_are_the_derivatives_and_four_of_them_are_continuous() {
        let mut s = C4Shaper::new(0.2, 10.0, 8.0, 1.0).expect("valid");
        let dt = 1e-4;
        let trace = run(&mut s, &[(0.5, 3.0), (1.5, 0.5), (8.0, 2.0)], dt);
        // Each derivative against central differences of the one below (not straddling a
        // target step, where the fifth derivative jumps and the difference of the third
        // is off by O(dt times the jump)).
        let straddles = |w: &[(f64, Jet)]| [0.5, 1.5].iter().any(|&t| w[0].0 <= t + 1e-9 && t <= w[2].0 + 1e-9);
        for w in trace.windows(3).filter(|w| !straddles(w)) {
            let (a, b, c) = (&w[0].1 .0, &w[1].1 .0, &w[2].1 .0);
            for n in 0..4 {
                let fd = (c[n] - a[n]) / (2.0 * dt);
                let scale = 1.0 + b[n + 1].abs();
                assert!(
                    (fd - b[n + 1]).abs() < 2e-3 * scale,
                    "order {} at {}: {fd} vs {}",
                    n + 1,
                    w[1].0,
                    b[n + 1]
                );
            }
        }
        // Across a target step the fourth derivative does not jump (only the fifth does).
        let jumps: f64 = trace
            .windows(2)
            .map(|w| (w[1].1 .0[4] - w[0].1 .0[4]).abs())
            .fold(0.0, f64::max);
        let peak = trace.iter().map(|(_, j)| j.0[4].abs()).fold(0.0, f64::max);
        assert!(jumps < 0.01 * peak, "largest step in f'''' {jumps} of {peak}");
        // It arrives.
        assert!((trace.last().expect("samples").1 .0[0] - 2.0).abs() < 1e-3);
    }

    #[test]
    fn the_signal_does_not_depend_on_the_sample_rate() {
        let mut fine = C4Shaper::new(0.2, 10.0, 8.0, 0.0).expect("valid");
        let mut coarse = fine.clone();
        let a = run(&mut fine, &[(1.0, 4.0)], 0.001);
        let b = run(&mut coarse, &[(1.0, 4.0)], 0.02);
        let last = |v: &[(f64, Jet)]| v.last().expect("samples").1;
        for n in 0..5 {
            assert!((last(&a).0[n] - last(&b).0[n]).abs() < 1e-9 * (1.0 + last(&a).0[n].abs()));
        }
    }

    #[test]
    fn continuing_takes_over_a_jet_exactly() {
        let jet = Jet([2.5, -0.8, 1.7, -3.0, 12.0]);
        let mut s = C4Shaper::continuing(&jet, 0.3, 0.3, 60.0, 8.0)
            .expect("valid")
            .expect("in range");
        for n in 0..5 {
            assert!(
                (s.jet().0[n] - jet.0[n]).abs() < 1e-9 * (1.0 + jet.0[n].abs()),
                "{n}: {:?}",
                s.jet()
            );
        }
        // and then goes where it is told
        for _ in 0..800 {
            s.step(0.01);
        }
        assert!((s.jet().value() - 0.3).abs() < 1e-3, "{:?}", s.jet());
        assert!(
            C4Shaper::continuing(&Jet([9.0, 0.0, 0.0, 0.0, 0.0]), 0.3, 0.3, 60.0, 8.0)
                .expect("valid")
                .is_none()
        );
        assert!(C4Shaper::continuing(&jet, f64::NAN, 0.3, 60.0, 8.0)
            .expect("valid")
            .is_none());
    }

    #[test]
    fn falls_keep_z_fd_positive_and_bad_targets_are_refused() {
        let lambda1 = 10.0;
        assert!(matches!(
            C4Shaper::new(0.09, lambda1, 8.0, 0.0),
            Err(ShaperError::TooFast { .. })
        ));
        let mut s = C4Shaper::new(0.11, lambda1, 8.0, 8.0).expect("valid");
        // The steepest fall: the largest force to zero.
        for (_, j) in run(&mut s, &[(3.0, 0.0)], 0.005) {
            assert!(j.0[1] + lambda1 * j.0[0] > 0.0, "{:?}", j.0);
            assert!(j.0[0] >= 0.0 && j.0[0] <= 8.0);
        }
        assert!(!s.set_target(9.0) && !s.set_target(-1.0) && !s.set_target(f64::NAN));
        assert_eq!((s.rejected, s.target_n()), (3, 0.0));
        // A bad step length changes nothing.
        let before = s.jet();
        assert_eq!(s.step(f64::NAN), before);
    }
}
