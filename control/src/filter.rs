//! The RISATE impedance filter (paper eq. 11) and the baseline of ref. [14].
//!
//! As printed:
//!
//! m_d·s̈_d + b_d·ṡ_d − K_s·(s_d − s_z) = −k·(z_f − z_f0) − ∫_{t0}^{t} (k·λ2·z_f + 2·λ3·sat_ε(z_f)) dτ
//!
//! with K_s = k1·(b_d + k1·m_d), z_f = ė_f + λ1·e_f, e_f = f_d − f, z_f0 = z_f(t0) and
//! s_d = s_z,d. We integrate the derivative-free state-space form of docs/control-law.md, so the
//! measured force is never differentiated except inside the bounded, integrated sat term:
//!
//! - ṡ_d = (p_m − k·e_f)/m_d, with p_m = m_d·ṡ_d + k·e_f
//! - ṗ_m = −b_d·ṡ_d ± K·(s_d − s_z) − k·λ1·e_f + k·z_f0 − k·λ2·(e_f − e_f0 + λ1·χ) − σ
//! - χ̇ = e_f,  σ̇ = 2·λ3·sat_ε(ẑ_f),  ẑ_f = ḟ_d − ḟ̂ + λ1·e_f
//!
//! **Choices where the paper is wrong or ambiguous** (one place, here):
//! - Eq. 16's printed sign (ė_s = +k1·e_s) is wrong: IBVS gives ė_s = −k1·e_s, and then
//!   the printed stiffness −K_s no longer cancels as the proof of Theorem 2 needs; it
//!   becomes positive feedback on s_d − s_z whenever the vehicle lags its setpoint.
//!   [`StiffnessSign::Consistent`] (**the default**) uses +k1·(b_d − k1·m_d)·(s_d − s_z),
//!   which cancels under the correct sign; [`StiffnessSign::Printed`] keeps eq. 11 as
//!   printed, for comparison (docs/results.md measures both).
//! - [`FilterVariant::Baseline`] is eq. 11 with λ2 = λ3 = 0 (paper Sec. VI-D3).
//!   Taken literally it keeps the k·z_f0 term and so leaves e_f∞ = z_f0/λ1 under a
//!   constant f_d; the likely intended baseline has no offset. [`OffsetTerm`] is the one
//!   switch for both filters; the scenario files say which they use.
//! - The filter starts at first contact t0 with s_d = s_z(t0), ṡ_d = 0 (p_m = k·e_f0),
//!   χ = σ = 0.
//! - **Lead limit** (ours, not the paper's): s_d is kept within `max_lead_m` of s_z, with
//!   ṡ_d set to zero at the bound. Without it, a detachment (Theorem 1's case) winds s_d
//!   arbitrarily far into the surface and the re-contact slams the tool in; with it, the
//!   IBVS term k1·(s_d − s_z) brings the tool back at k1·max_lead (6 cm/s by default) while
//!   χ and σ keep their memory. In normal tracking |s_d − s_z| stays well inside the bound.

use serde::{Deserialize, Serialize};

/// sat_ε(δ) = δ/ε for |δ| ≤ ε, sign(δ) beyond (eq. 10).
pub fn sat(delta: f64, epsilon: f64) -> f64 {
    (delta / epsilon).clamp(-1.0, 1.0)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FilterVariant {
    /// Eq. 11 with the table's λ2, λ3.
    Risate,
    /// Ref. [14]'s filter: eq. 11 with λ2 = λ3 = 0 (the configured λ2, λ3 are ignored).
    Baseline,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OffsetTerm {
    /// −k·(z_f − z_f0): as printed.
    #[serde(rename = "z_f0")]
    ZF0,
    /// −k·z_f: no initial offset (z_f0 := 0).
    None,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StiffnessSign {
    /// −k1·(b_d + k1·m_d)·(s_d − s_z) on the left-hand side, as printed.
    Printed,
    /// +k1·(b_d − k1·m_d)·(s_d − s_z): consistent with ė_s = −k1·e_s.
    Consistent,
}

/// The filter's gains (paper Tables I/II) and the choices above.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    pub m_d: f64,
    pub b_d: f64,
    pub k: f64,
    pub k1: f64,
    pub lambda1: f64,
    pub lambda2: f64,
    pub lambda3: f64,
    pub epsilon: f64,
    pub variant: FilterVariant,
    pub offset: OffsetTerm,
    pub stiffness: StiffnessSign,
    /// Largest integration step; a longer `dt` is split into equal sub-steps.
    pub max_step_s: f64,
    /// Bound on |s_d − s_z| (see the module docs); `f64::INFINITY` disables it.
    pub max_lead_m: f64,
}

impl FilterParams {
    /// (λ2, λ3) in effect: zero for the baseline.
    pub fn effective_lambdas(&self) -> (f64, f64) {
        match self.variant {
            FilterVariant::Risate => (self.lambda2, self.lambda3),
            FilterVariant::Baseline => (0.0, 0.0),
        }
    }

    /// The coefficient multiplying (s_d − s_z) in ṗ_m.
    fn stiffness_coefficient(&self) -> f64 {
        match self.stiffness {
            StiffnessSign::Printed => self.k1 * (self.b_d + self.k1 * self.m_d),
            StiffnessSign::Consistent => -self.k1 * (self.b_d - self.k1 * self.m_d),
        }
    }
}

/// One tick's inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterInput {
    /// Measured contact force f, N.
    pub force_n: f64,
    /// ḟ̂: a dirty derivative of the measured force, N/s (only used inside sat).
    pub force_rate_est_nps: f64,
    /// f_d and ḟ_d.
    pub desired_n: f64,
    pub desired_rate_nps: f64,
    /// The current feature s_z (held between camera frames).
    pub s_z: f64,
}

impl FilterInput {
    pub fn force_error(&self) -> f64 {
        self.desired_n - self.force_n
    }

    /// ẑ_f = ḟ_d − ḟ̂ + λ1·e_f.
    pub fn z_f(&self, lambda1: f64) -> f64 {
        self.desired_rate_nps - self.force_rate_est_nps + lambda1 * self.force_error()
    }
}

/// The filter's state (docs/control-law.md's derivative-free form).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterState {
    pub s_d: f64,
    /// p_m = m_d·ṡ_d + k·e_f.
    pub p_m: f64,
    /// χ = ∫ e_f.
    pub chi: f64,
    /// σ = ∫ 2·λ3·sat_ε(ẑ_f).
    pub sigma: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterOutput {
    /// s_z,d.
    pub s_d: f64,
    /// ṡ_z,d.
    pub s_d_rate: f64,
    /// ẑ_f at this tick.
    pub z_f: f64,
}

/// The running filter, started at first contact.
#[derive(Debug, Clone, Copy)]
pub struct ImpedanceFilter {
    params: FilterParams,
    state: FilterState,
    e_f0: f64,
    z_f0: f64,
}

impl ImpedanceFilter {
    /// Starts the filter at t0: s_d = s_z(t0), ṡ_d = 0, χ = σ = 0.
    pub fn start(params: FilterParams, at_t0: &FilterInput) -> Self {
        let e_f0 = at_t0.force_error();
        let z_f0 = match params.offset {
            OffsetTerm::ZF0 => at_t0.z_f(params.lambda1),
            OffsetTerm::None => 0.0,
        };
        ImpedanceFilter {
            params,
            state: FilterState {
                s_d: at_t0.s_z,
                p_m: params.k * e_f0,
                chi: 0.0,
                sigma: 0.0,
            },
            e_f0,
            z_f0,
        }
    }

    pub fn params(&self) -> &FilterParams {
        &self.params
    }

    pub fn state(&self) -> &FilterState {
        &self.state
    }

    /// z_f0 as used (0 with [`OffsetTerm::None`]).
    pub fn z_f0(&self) -> f64 {
        self.z_f0
    }

    fn rate(&self, e_f: f64) -> f64 {
        (self.state.p_m - self.params.k * e_f) / self.params.m_d
    }

    /// Advances the filter by `dt` seconds with inputs held over the interval.
    pub fn update(&mut self, input: &FilterInput, dt: f64) -> FilterOutput {
        let p = self.params;
        let (lambda2, lambda3) = p.effective_lambdas();
        let e_f = input.force_error();
        let z_f = input.z_f(p.lambda1);
        let sat_term = 2.0 * lambda3 * sat(z_f, p.epsilon);
        let stiffness = p.stiffness_coefficient();
        let steps = (dt / p.max_step_s).ceil().max(1.0);
        let h = dt / steps;
        for _ in 0..steps as u32 {
            let s = self.state;
            let s_d_rate = self.rate(e_f);
            let p_m_rate = -p.b_d * s_d_rate + stiffness * (s.s_d - input.s_z) - p.k * p.lambda1 * e_f
                + p.k * self.z_f0
                - p.k * lambda2 * (e_f - self.e_f0 + p.lambda1 * s.chi)
                - s.sigma;
            self.state = FilterState {
                s_d: s.s_d + h * s_d_rate,
                p_m: s.p_m + h * p_m_rate,
                chi: s.chi + h * e_f,
                sigma: s.sigma + h * sat_term,
            };
            let lead = self.state.s_d - input.s_z;
            if lead.abs() > p.max_lead_m {
                self.state.s_d = input.s_z + p.max_lead_m * lead.signum();
                // ṡ_d = 0 at the bound.
                self.state.p_m = p.k * e_f;
            }
        }
        FilterOutput {
            s_d: self.state.s_d,
            s_d_rate: self.rate(e_f),
            z_f,
        }
    }
}

/// A first-order "dirty" derivative ḟ̂ = s/(τ·s + 1)·f, discretized by backward Euler
/// (stable for any step).
#[derive(Debug, Clone, Copy)]
pub struct DirtyDerivative {
    tau_s: f64,
    lowpass: Option<f64>,
    rate: f64,
}

impl DirtyDerivative {
    pub fn new(tau_s: f64) -> Self {
        DirtyDerivative {
            tau_s,
            lowpass: None,
            rate: 0.0,
        }
    }

    pub fn update(&mut self, x: f64, dt: f64) -> f64 {
        let y = match self.lowpass {
            None => x,
            Some(y) => (self.tau_s * y + dt * x) / (self.tau_s + dt),
        };
        self.lowpass = Some(y);
        self.rate = (x - y) / self.tau_s;
        self.rate
    }

    pub fn rate(&self) -> f64 {
        self.rate
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table1() -> FilterParams {
        FilterParams {
            m_d: 2.0,
            b_d: 50.0,
            k: 0.2,
            k1: 0.2,
            lambda1: 60.0,
            lambda2: 0.16,
            lambda3: 1e-3,
            epsilon: 0.3,
            variant: FilterVariant::Risate,
            offset: OffsetTerm::ZF0,
            stiffness: StiffnessSign::Printed,
            max_step_s: 1.0,
            max_lead_m: f64::INFINITY,
        }
    }

    /// Smooth test signals with exact derivatives.
    fn force(t: f64) -> (f64, f64) {
        (1.5 + 0.5 * (2.0 * t).sin() + 0.2 * t, (2.0 * t).cos() + 0.2)
    }

    fn desired(t: f64) -> (f64, f64) {
        let w = std::f64::consts::PI / 5.0;
        (2.0 - (w * t).cos(), w * (w * t).sin())
    }

    fn s_z(t: f64) -> f64 {
        0.3 + 0.01 * (1.3 * t).sin()
    }

    fn input(t: f64) -> FilterInput {
        let (f, df) = force(t);
        let (fd, dfd) = desired(t);
        FilterInput {
            force_n: f,
            force_rate_est_nps: df,
            desired_n: fd,
            desired_rate_nps: dfd,
            s_z: s_z(t),
        }
    }

    /// Runs the filter at step `dt` over [0, T] and returns the worst residual of eq. 11
    /// (both sides evaluated from the filter's own output and the exact signals).
    fn eq11_residual(params: FilterParams, dt: f64) -> f64 {
        let total = 4.0;
        let n = (total / dt).round() as usize;
        let mut filter = ImpedanceFilter::start(params, &input(0.0));
        // Eq. 11 written out from the paper, independently of the code under test.
        let (lambda2, lambda3) = match params.variant {
            FilterVariant::Risate => (params.lambda2, params.lambda3),
            FilterVariant::Baseline => (0.0, 0.0),
        };
        let z_f = |t: f64| {
            let (f, df) = force(t);
            let (fd, dfd) = desired(t);
            (dfd - df) + params.lambda1 * (fd - f)
        };
        let z_f0 = match params.offset {
            OffsetTerm::ZF0 => z_f(0.0),
            OffsetTerm::None => 0.0,
        };
        let (m_d, b_d, k1) = (params.m_d, params.b_d, params.k1);
        // LHS stiffness term, + c·(s_d − s_z) on the left-hand side.
        let stiffness_lhs = match params.stiffness {
            StiffnessSign::Printed => -k1 * (b_d + k1 * m_d),
            StiffnessSign::Consistent => k1 * (b_d - k1 * m_d),
        };
        let mut s_d = vec![filter.state().s_d];
        let mut integral = vec![0.0];
        for i in 0..n {
            let t = i as f64 * dt;
            filter.update(&input(t), dt);
            s_d.push(filter.state().s_d);
            // ∫ (k·λ2·z_f + 2·λ3·sat(z_f)) by the trapezoid rule on a fine grid.
            let g = |t: f64| params.k * lambda2 * z_f(t) + 2.0 * lambda3 * sat(z_f(t), params.epsilon);
            let sub = 20;
            let mut acc = 0.0;
            for j in 0..sub {
                let (a, b) = (t + dt * j as f64 / sub as f64, t + dt * (j + 1) as f64 / sub as f64);
                acc += 0.5 * (g(a) + g(b)) * (b - a);
            }
            integral.push(integral[i] + acc);
        }
        let mut worst: f64 = 0.0;
        // Skip the first steps, where the discrete start is still settling.
        for i in 10..n - 1 {
            let t = i as f64 * dt;
            let v = (s_d[i + 1] - s_d[i - 1]) / (2.0 * dt);
            let acc = (s_d[i + 1] - 2.0 * s_d[i] + s_d[i - 1]) / (dt * dt);
            let lhs = m_d * acc + b_d * v + stiffness_lhs * (s_d[i] - s_z(t));
            let rhs = -params.k * (z_f(t) - z_f0) - integral[i];
            worst = worst.max((lhs - rhs).abs());
        }
        worst
    }

    /// The discrete filter converges to eq. 11 at first order in Δt.
    #[test]
    fn filter_satisfies_its_defining_equation() {
        for params in [
            table1(),
            FilterParams {
                stiffness: StiffnessSign::Consistent,
                ..table1()
            },
            FilterParams {
                variant: FilterVariant::Baseline,
                offset: OffsetTerm::None,
                ..table1()
            },
            FilterParams {
                lambda1: 10.0,
                k: 0.3,
                lambda3: 0.1,
                stiffness: StiffnessSign::Consistent,
                ..table1()
            },
        ] {
            let coarse = eq11_residual(params, 2e-3);
            let fine = eq11_residual(params, 2e-4);
            // The right-hand side is O(k·λ1·|e_f|) ≈ 10–30 here.
            assert!(fine < 0.05, "residual {fine} at dt = 2e-4 ({params:?})");
            assert!(coarse / fine > 5.0, "not converging: {coarse} -> {fine}");
        }
    }

    /// Sub-stepping: one update of 10 ms equals two of 5 ms with the same held input.
    #[test]
    fn long_steps_are_split() {
        let params = FilterParams {
            max_step_s: 0.005,
            ..table1()
        };
        let inp = input(0.3);
        let mut a = ImpedanceFilter::start(params, &input(0.0));
        let mut b = a;
        a.update(&inp, 0.01);
        b.update(&inp, 0.005);
        b.update(&inp, 0.005);
        assert_eq!(a.state(), b.state());
    }

    /// An ideal plant (s_z follows s_d exactly, f = k_e·(l − s_z)) under a constant f_d:
    /// the baseline with z_f0 keeps e_f∞ = z_f0/λ1; without it, and RISATE, converge.
    #[test]
    fn steady_state_offsets_match_the_analysis() {
        let (k_e, contact) = (100.0, 0.3);
        let run = |params: FilterParams, seconds: f64| -> (f64, f64) {
            let f_d = 2.0;
            let dt = 1e-3;
            // Start touching lightly, moving in at 5 cm/s.
            let mut s = contact - 0.002;
            let mut derivative = DirtyDerivative::new(0.03);
            let mut f = k_e * (contact - s);
            derivative.update(f, dt);
            let first = FilterInput {
                force_n: f,
                force_rate_est_nps: 5.0,
                desired_n: f_d,
                desired_rate_nps: 0.0,
                s_z: s,
            };
            let mut filter = ImpedanceFilter::start(params, &first);
            for _ in 0..(seconds / dt) as usize {
                f = k_e * (contact - s).max(0.0);
                let rate = derivative.update(f, dt);
                let out = filter.update(
                    &FilterInput {
                        force_n: f,
                        force_rate_est_nps: rate,
                        desired_n: f_d,
                        desired_rate_nps: 0.0,
                        s_z: s,
                    },
                    dt,
                );
                s = out.s_d;
            }
            (f_d - f, filter.z_f0() / params.lambda1)
        };
        let baseline_offset = FilterParams {
            variant: FilterVariant::Baseline,
            ..table1()
        };
        let (e_inf, predicted) = run(baseline_offset, 20.0);
        assert!(predicted.abs() > 0.5, "the start must be off-equilibrium");
        assert!(
            (e_inf - predicted).abs() < 0.02 * predicted.abs(),
            "{e_inf} vs {predicted}"
        );
        let baseline = FilterParams {
            offset: OffsetTerm::None,
            ..baseline_offset
        };
        assert!(run(baseline, 20.0).0.abs() < 1e-3);
        // RISATE removes the offset through the λ2 integral (time constant ≈ 1/λ2 ≈ 6 s).
        assert!(run(table1(), 60.0).0.abs() < 0.02);
    }

    /// Detached (f = 0, Theorem 1's case): without the limit s_d runs away; with it s_d
    /// stays max_lead from s_z and stops there.
    #[test]
    fn lead_limit_bounds_the_windup_of_a_detachment() {
        let run = |max_lead_m: f64| {
            let params = FilterParams { max_lead_m, ..table1() };
            let detached = |t: f64| FilterInput {
                force_n: 0.0,
                force_rate_est_nps: 0.0,
                desired_n: desired(t).0,
                desired_rate_nps: desired(t).1,
                s_z: 0.4,
            };
            let mut f = ImpedanceFilter::start(params, &detached(0.0));
            let mut out = f.update(&detached(0.0), 0.005);
            for i in 1..1000 {
                out = f.update(&detached(i as f64 * 0.005), 0.005);
            }
            out
        };
        let free = run(f64::INFINITY);
        assert!(
            free.s_d < 0.4 - 1.0,
            "unbounded filter should wind far in: {}",
            free.s_d
        );
        let bounded = run(0.3);
        assert!((bounded.s_d - 0.1).abs() < 1e-12);
        assert_eq!(bounded.s_d_rate, 0.0);
    }

    #[test]
    fn dirty_derivative_tracks_a_ramp() {
        let mut d = DirtyDerivative::new(0.03);
        let dt = 0.005;
        let mut last = 0.0;
        for i in 0..200 {
            last = d.update(3.0 * i as f64 * dt, dt);
        }
        assert!((last - 3.0).abs() < 1e-6);
        assert_eq!(sat(0.15, 0.3), 0.5);
        assert_eq!(sat(-2.0, 0.3), -1.0);
    }
}
