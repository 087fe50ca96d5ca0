//! The contact's stiffness, estimated while pressing: what the force feed-forward needs to
//! turn a change of f_d into the motion that makes it (docs/control-law.md, "The spring's
//! motion fed forward").
//!
//! Pressing on a surface of stiffness k_e, the tool's tip sits x = f/k_e deep, so a force
//! reference f_d asks the tip to move by ḟ_d/k_e and accelerate by f̈_d/k_e. k_e is the
//! surface's, not the vehicle's, and a user does not know it. It is the slope of the
//! measured force against the tip's depth along the tool axis: both are low-passed
//! ([`PREFILTER_S`]) and regressed over an exponential window ([`WINDOW_S`]),
//! f − f̄ = k·(x − x̄). The estimate is kept as a compliance c = 1/k, which is what the
//! feed-forward multiplies, starts at 0 (infinitely stiff: nothing fed forward) and moves
//! toward each new slope over the same window, so the feed-forward grows smoothly from
//! nothing as the estimate forms. The depth must have moved (its deviation over the window
//! at least [`MIN_EXCITATION_M`], a few times the tip's noise) for a slope to count:
//! pressing at a constant force shows only noise, and the estimate then holds. The
//! compliance is bounded by 1/[`MIN_STIFFNESS_NPM`].

use nalgebra::Vector3;

/// The low-pass on the force and the depth before the regression, s (the force sensor's
/// 0.1 N and the tip's ≈ 1 mm of noise at 200 Hz, down to their part below ≈ 3 Hz).
pub const PREFILTER_S: f64 = 0.05;
/// The regression's exponential window, and the time the compliance takes to follow a new
/// slope, s: a few periods of the slowest f_d a hand makes, short against a press.
pub const WINDOW_S: f64 = 4.0;
/// The depth's deviation over the window below which it shows no slope, m.
pub const MIN_EXCITATION_M: f64 = 0.001;
/// The softest surface the estimate believes, N/m: softer, the feed-forward would ask a
/// tip 2 cm deep per newton to follow a hand's f_d at 1–2 Hz, an acceleration the attitude
/// loop cannot give in time; it then feeds forward what a 50 N/m surface needs, less.
pub const MIN_STIFFNESS_NPM: f64 = 50.0;

/// Estimates the contact's compliance 1/k_e from the measured force and the tip's depth.
#[derive(Debug, Clone, Copy, Default)]
pub struct StiffnessEstimator {
    /// Where the tip was at the first sample (the depth's origin).
    origin_m: Option<Vector3<f64>>,
    /// The low-passed force and depth, and their windowed means and (co)variance.
    filtered: Option<(f64, f64)>,
    mean_force_n: f64,
    mean_depth_m: f64,
    var_depth_m2: f64,
    cov_nm: f64,
    compliance_mpn: f64,
}

impl StiffnessEstimator {
    /// Nothing known: the compliance is zero.
    pub fn new() -> Self {
        StiffnessEstimator::default()
    }

    /// One sample: the measured force (N), and the tip's position and the tool axis (unit,
    /// into the surface) in the world, `dt` after the last. The depth is the tip's travel
    /// along the tool axis from where the first sample found it: measured from a point in
    /// the world, the axis's own turning with the vehicle's attitude would read as depth.
    pub fn update(&mut self, force_n: f64, tip_m: &Vector3<f64>, axis: &Vector3<f64>, dt: f64) {
        let origin = *self.origin_m.get_or_insert(*tip_m);
        self.update_depth(force_n, axis.dot(&(tip_m - origin)), dt);
    }

    /// One sample as the measured force (N) and the tip's depth (m, any fixed origin;
    /// deeper is larger), `dt` after the last.
    pub fn update_depth(&mut self, force_n: f64, depth_m: f64, dt: f64) {
        let (mut f, mut x) = self.filtered.unwrap_or((force_n, depth_m));
        if self.filtered.is_none() {
            (self.mean_force_n, self.mean_depth_m) = (force_n, depth_m);
        } else {
            let a = dt / (PREFILTER_S + dt);
            toward(&mut f, force_n, a);
            toward(&mut x, depth_m, a);
        }
        self.filtered = Some((f, x));
        let a = dt / (WINDOW_S + dt);
        toward(&mut self.mean_force_n, f, a);
        toward(&mut self.mean_depth_m, x, a);
        let (df, dx) = (f - self.mean_force_n, x - self.mean_depth_m);
        toward(&mut self.var_depth_m2, dx * dx, a);
        toward(&mut self.cov_nm, dx * df, a);
        if self.var_depth_m2 >= MIN_EXCITATION_M * MIN_EXCITATION_M && self.cov_nm > 0.0 {
            let slope_compliance = (self.var_depth_m2 / self.cov_nm).min(1.0 / MIN_STIFFNESS_NPM);
            toward(&mut self.compliance_mpn, slope_compliance, a);
        }
    }

    /// 1/k̂_e, m/N: zero until the depth has moved.
    pub fn compliance_mpn(&self) -> f64 {
        self.compliance_mpn
    }
}

/// One step of a first-order lag with weight `a` = dt/(τ + dt).
fn toward(state: &mut f64, target: f64, a: f64) {
    *state += a * (target - *state);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tip pressed on a spring by a sine force, its depth and the force read with noise.
    fn press(k_e: f64, amplitude_n: f64, period_s: f64, duration_s: f64, seed: u64) -> StiffnessEstimator {
        let dt = 0.005;
        let mut rng = seed;
        let mut gaussian = move || {
            // Sum of 12 uniforms (Irwin–Hall), deterministic and good enough for noise.
            (0..12)
                .map(|_| {
                    rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    (rng >> 11) as f64 / (1u64 << 53) as f64
                })
                .sum::<f64>()
                - 6.0
        };
        let mut est = StiffnessEstimator::new();
        for i in 0..(duration_s / dt) as usize {
            let t = i as f64 * dt;
            let f = 2.0 + amplitude_n * (2.0 * std::f64::consts::PI * t / period_s).sin();
            // The tip at f/k_e past a surface 0.3 m away; 0.1 N and 1 mm of noise.
            est.update_depth(f + 0.1 * gaussian(), 0.3 + f / k_e + 0.001 * gaussian(), dt);
        }
        est
    }

    #[test]
    fn the_slope_of_force_against_depth_is_the_stiffness() {
        for k_e in [60.0, 100.0, 300.0] {
            let k_hat = 1.0 / press(k_e, 0.5, 2.0, 30.0, 7).compliance_mpn();
            assert!((k_hat / k_e - 1.0).abs() < 0.1, "k_e {k_e}: estimated {k_hat:.1} N/m");
        }
    }

    #[test]
    fn a_constant_force_teaches_nothing() {
        // Only noise moves the depth: the compliance stays at zero (nothing fed forward).
        assert_eq!(press(100.0, 0.0, 2.0, 30.0, 3).compliance_mpn(), 0.0);
    }

    #[test]
    fn a_surface_softer_than_the_bound_is_fed_forward_as_the_bound() {
        let c = press(20.0, 0.5, 2.0, 40.0, 5).compliance_mpn();
        assert!(
            c <= 1.0 / MIN_STIFFNESS_NPM + 1e-12 && c > 0.9 / MIN_STIFFNESS_NPM,
            "{c}"
        );
    }

    #[test]
    fn the_estimate_forms_over_the_window_without_a_step() {
        // After one window the compliance is part of the way there, after five most of it.
        let early = press(100.0, 0.5, 2.0, WINDOW_S, 11).compliance_mpn();
        let late = press(100.0, 0.5, 2.0, 5.0 * WINDOW_S, 11).compliance_mpn();
        assert!(early > 0.0 && early < 0.8 / 100.0, "{early}");
        assert!(late > 0.9 / 100.0, "{late}");
    }
}
