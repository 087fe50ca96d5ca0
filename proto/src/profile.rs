//! Desired contact-force profiles f_d(t) and their time derivatives.
//!
//! The paper's stability analysis assumes f_d ∈ C⁴ (Sec. IV-A). Every profile here is
//! evaluated analytically as a [`Jet`]: f_d and its first four derivatives, so the C⁴
//! property is something a test can check rather than a comment.
//!
//! Time `t_s` is measured from the start of the profile (the paper's t0, the first
//! contact). Before 0 a profile holds its initial value; after its duration it holds its
//! final value (both with zero derivatives), which keeps it C⁴ only where the profile
//! itself starts and ends flat: [`ForceProfile::validate`] checks that.
//!
//! ## How the smoothed trapezoid is made C⁴
//! The paper's "smoothed trapezoid" is f_sine on the rise, 3 N held for 10 s, f_sine on
//! the fall. It joins the hold at the sine's peak, where the first derivative is zero but
//! the second jumps from −A·ω² to 0: only C¹. We blend instead of switching:
//!
//! f(t) = P − (P − g(t))·(1 − w(t))
//!
//! where P is the peak, g is the paper's piecewise profile, and w is a degree-9
//! "smoothstep" S(x) = 126x⁵ − 420x⁶ + 540x⁷ − 315x⁸ + 70x⁹ rising 0 → 1 over the
//! `blend_s` seconds before the hold (and falling 1 → 0 over the `blend_s` after it).
//! S has zero derivatives of orders 1–4 at both ends, so at every join each term of the
//! Leibniz expansion of (P − g)·(1 − w) up to order 4 vanishes on one side and matches on
//! the other: f is C⁴ (not C⁵). Inside the hold both sides give P exactly, and since
//! 0 ≤ w ≤ 1 and g ≤ P the blend never overshoots the peak.

use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Number of derivatives carried by a [`Jet`] beyond the value.
pub const JET_ORDER: usize = 4;

/// The longest profile accepted (validation samples it every millisecond).
pub const MAX_DURATION_S: f64 = 3600.0;

/// A value and its first four time derivatives: `[f, ḟ, f̈, f⃛, f⁗]`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Jet(pub [f64; JET_ORDER + 1]);

impl Jet {
    /// A constant: value `v`, all derivatives zero.
    pub fn constant(v: f64) -> Self {
        let mut d = [0.0; JET_ORDER + 1];
        d[0] = v;
        Jet(d)
    }

    pub fn value(&self) -> f64 {
        self.0[0]
    }

    pub fn rate(&self) -> f64 {
        self.0[1]
    }

    /// Product rule (Leibniz) up to order four.
    pub fn mul(&self, other: &Jet) -> Jet {
        const BINOM: [[f64; 5]; 5] = [
            [1.0, 0.0, 0.0, 0.0, 0.0],
            [1.0, 1.0, 0.0, 0.0, 0.0],
            [1.0, 2.0, 1.0, 0.0, 0.0],
            [1.0, 3.0, 3.0, 1.0, 0.0],
            [1.0, 4.0, 6.0, 4.0, 1.0],
        ];
        let mut out = [0.0; JET_ORDER + 1];
        for (n, slot) in out.iter_mut().enumerate() {
            for (k, binom) in BINOM[n].iter().enumerate().take(n + 1) {
                *slot += binom * self.0[k] * other.0[n - k];
            }
        }
        Jet(out)
    }

    pub fn scale(&self, s: f64) -> Jet {
        Jet(self.0.map(|d| d * s))
    }

    pub fn add(&self, other: &Jet) -> Jet {
        let mut out = self.0;
        for (o, b) in out.iter_mut().zip(other.0) {
            *o += b;
        }
        Jet(out)
    }

    /// `c − self`.
    pub fn sub_from(&self, c: f64) -> Jet {
        let mut out = self.0.map(|d| -d);
        out[0] += c;
        Jet(out)
    }
}

/// Degree-9 smoothstep on [0, 1] with derivatives, clamped outside.
/// S(0) = 0, S(1) = 1 and S', S'', S''', S'''' vanish at both ends.
fn smoothstep9(x: f64) -> Jet {
    if x <= 0.0 {
        return Jet::constant(0.0);
    }
    if x >= 1.0 {
        return Jet::constant(1.0);
    }
    // S(x) = Σ c_k x^k, k = 5..9.
    const C: [(i32, f64); 5] = [(5, 126.0), (6, -420.0), (7, 540.0), (8, -315.0), (9, 70.0)];
    let mut out = [0.0; JET_ORDER + 1];
    for (order, slot) in out.iter_mut().enumerate() {
        for &(k, c) in &C {
            // d^order/dx^order of x^k = k!/(k-order)! x^(k-order)
            let mut coef = c;
            for j in 0..order as i32 {
                coef *= f64::from(k - j);
            }
            *slot += coef * x.powi(k - order as i32);
        }
    }
    Jet(out)
}

/// `S((t − start)/width)` as a function of t (chain rule on the time scale).
fn ramp(t: f64, start: f64, width: f64) -> Jet {
    let s = smoothstep9((t - start) / width);
    let mut out = s.0;
    let mut scale = 1.0;
    for d in out.iter_mut().skip(1) {
        scale /= width;
        *d *= scale;
    }
    Jet(out)
}

/// A raised cosine `mean − amplitude·cos(2π t / period)` with derivatives.
fn cosine(t: f64, mean: f64, amplitude: f64, period: f64) -> Jet {
    let w = 2.0 * PI / period;
    let (s, c) = (w * t).sin_cos();
    Jet([
        mean - amplitude * c,
        amplitude * w * s,
        amplitude * w * w * c,
        -amplitude * w.powi(3) * s,
        -amplitude * w.powi(4) * c,
    ])
}

/// `sin(φ(t))` of a linear chirp φ(t) = 2π(f0·t + (f1 − f0)·t²/(2T)), with derivatives
/// (Faà di Bruno with φ‴ = 0): a = φ̇, b = φ̈.
fn chirp_sine(t: f64, start_hz: f64, end_hz: f64, duration_s: f64) -> Jet {
    let k = (end_hz - start_hz) / duration_s;
    let phase = 2.0 * PI * (start_hz * t + 0.5 * k * t * t);
    let a = 2.0 * PI * (start_hz + k * t);
    let b = 2.0 * PI * k;
    let (s, c) = phase.sin_cos();
    Jet([
        s,
        c * a,
        -s * a * a + c * b,
        -c * a.powi(3) - 3.0 * s * a * b,
        s * a.powi(4) - 6.0 * c * a * a * b - 3.0 * s * b * b,
    ])
}

/// A desired-force profile, as an operator or a scenario file names it.
///
/// In TOML: `kind = "sine"` plus the fields of that variant, e.g.
/// `{ kind = "sine", mean_n = 2.0, amplitude_n = 1.0, period_s = 10.0, duration_s = 30.0 }`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ForceProfile {
    /// A constant force.
    Constant { force_n: f64, duration_s: f64 },
    /// A C⁴ ramp (degree-9 smoothstep) from `from_n` to `to_n` over `ramp_s`, then held.
    Ramp {
        from_n: f64,
        to_n: f64,
        ramp_s: f64,
        duration_s: f64,
    },
    /// The paper's f_sine: `mean − amplitude·cos(2π t/period)`. Table I: 2, 1, 10 s.
    Sine {
        mean_n: f64,
        amplitude_n: f64,
        period_s: f64,
        duration_s: f64,
    },
    /// The paper's smoothed trapezoid: the rising half-period of the sine, `hold_s` at the
    /// peak, the falling half-period; C⁴ blends of `blend_s` into and out of the hold
    /// (see the module docs). Paper: mean 2, amplitude 1, period 10 s, hold 10 s.
    Trapezoid {
        mean_n: f64,
        amplitude_n: f64,
        period_s: f64,
        hold_s: f64,
        blend_s: f64,
    },
    /// A linear chirp around `mean_n`: `mean + amplitude·w(t)·sin(φ(t))`, the frequency
    /// sweeping from `start_hz` to `end_hz` over `duration_s`; the envelope w fades in over
    /// the first `blend_s` and out over the last (degree-9 smoothsteps), so the profile
    /// starts and ends flat at the mean and is C⁴ everywhere.
    Chirp {
        mean_n: f64,
        amplitude_n: f64,
        start_hz: f64,
        end_hz: f64,
        duration_s: f64,
        blend_s: f64,
    },
}

/// The numbers of [`ForceProfile::operator_defaults`]: the paper's f_sine and trapezoid
/// (Table I: mean 2 N, amplitude 1 N, period 10 s, a 10 s hold), 30 s of it, a 2 N
/// constant and a 1 → 3 N ramp over 5 s.
pub mod defaults {
    pub const MEAN_N: f64 = 2.0;
    pub const AMPLITUDE_N: f64 = 1.0;
    pub const PERIOD_S: f64 = 10.0;
    pub const HOLD_S: f64 = 10.0;
    pub const BLEND_S: f64 = 1.0;
    pub const DURATION_S: f64 = 30.0;
    pub const FORCE_N: f64 = 2.0;
    pub const FROM_N: f64 = 1.0;
    pub const TO_N: f64 = 3.0;
    pub const RAMP_S: f64 = 5.0;
}

/// Why a profile cannot be flown.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    #[error(transparent)]
    BadParameter(#[from] crate::validate::Invalid),
    #[error("profile force {value_n:.3} N at t = {t_s:.3} s is outside [{min_n}, {max_n}] N")]
    OutOfRange {
        t_s: f64,
        value_n: f64,
        min_n: f64,
        max_n: f64,
    },
    #[error("z_f,d = ḟ_d + λ1·f_d = {value:.3} ≤ 0 at t = {t_s:.3} s: Theorem 1 (re-contact) needs it positive")]
    ZfdNotPositive { t_s: f64, value: f64 },
    #[error("profile does not end flat (ḟ_d = {rate:.3} N/s at its end): holding its last value would break C⁴")]
    NotFlatAtEnd { rate: f64 },
}

impl ForceProfile {
    /// The paper's f_sine(t) = 2 − cos(π t / 5) N, for `duration_s`.
    pub fn paper_sine(duration_s: f64) -> Self {
        ForceProfile::Sine {
            mean_n: defaults::MEAN_N,
            amplitude_n: defaults::AMPLITUDE_N,
            period_s: defaults::PERIOD_S,
            duration_s,
        }
    }

    /// The profiles an operator picks from, with the values they start from (the paper's
    /// f_sine and trapezoid, a constant, a ramp): `aerotouch-ground`'s options, the web
    /// panel's form (its server's `GET /api/profiles`) and the fields a panel command
    /// leaves out all come from here.
    pub fn operator_defaults() -> [ForceProfile; 4] {
        use defaults::*;
        [
            ForceProfile::paper_sine(DURATION_S),
            ForceProfile::paper_trapezoid(BLEND_S),
            ForceProfile::Constant {
                force_n: FORCE_N,
                duration_s: DURATION_S,
            },
            ForceProfile::Ramp {
                from_n: FROM_N,
                to_n: TO_N,
                ramp_s: RAMP_S,
                duration_s: DURATION_S,
            },
        ]
    }

    /// The operator default of a kind (`sine`, `trapezoid`, `constant`, `ramp`).
    pub fn operator_default(kind: &str) -> Option<ForceProfile> {
        Self::operator_defaults().into_iter().find(|p| p.kind() == kind)
    }

    /// The profile's `kind` as in its files and messages.
    pub fn kind(&self) -> &'static str {
        match self {
            ForceProfile::Constant { .. } => "constant",
            ForceProfile::Ramp { .. } => "ramp",
            ForceProfile::Sine { .. } => "sine",
            ForceProfile::Trapezoid { .. } => "trapezoid",
            ForceProfile::Chirp { .. } => "chirp",
        }
    }

    /// The paper's smoothed trapezoid with a C⁴ blend of `blend_s`.
    pub fn paper_trapezoid(blend_s: f64) -> Self {
        ForceProfile::Trapezoid {
            mean_n: defaults::MEAN_N,
            amplitude_n: defaults::AMPLITUDE_N,
            period_s: defaults::PERIOD_S,
            hold_s: defaults::HOLD_S,
            blend_s,
        }
    }

    /// How long the profile runs, in seconds from its start.
    pub fn duration_s(&self) -> f64 {
        match *self {
            ForceProfile::Constant { duration_s, .. }
            | ForceProfile::Ramp { duration_s, .. }
            | ForceProfile::Sine { duration_s, .. }
            | ForceProfile::Chirp { duration_s, .. } => duration_s,
            ForceProfile::Trapezoid { period_s, hold_s, .. } => period_s + hold_s,
        }
    }

    /// f_d and its first four derivatives at `t_s` seconds from the profile start.
    pub fn eval(&self, t_s: f64) -> Jet {
        let t = t_s.clamp(0.0, self.duration_s());
        let held = t != t_s;
        let jet = match *self {
            ForceProfile::Constant { force_n, .. } => Jet::constant(force_n),
            ForceProfile::Ramp {
                from_n, to_n, ramp_s, ..
            } => ramp(t, 0.0, ramp_s).scale(to_n - from_n).add(&Jet::constant(from_n)),
            ForceProfile::Sine {
                mean_n,
                amplitude_n,
                period_s,
                ..
            } => cosine(t, mean_n, amplitude_n, period_s),
            ForceProfile::Trapezoid {
                mean_n,
                amplitude_n,
                period_s,
                hold_s,
                blend_s,
            } => {
                let peak = mean_n + amplitude_n;
                let half = 0.5 * period_s;
                // g: the paper's piecewise profile (rise, hold, fall).
                let (g, w) = if t < half {
                    let w = ramp(t, half - blend_s, blend_s);
                    (cosine(t, mean_n, amplitude_n, period_s), w)
                } else if t < half + hold_s {
                    (Jet::constant(peak), Jet::constant(1.0))
                } else {
                    let w = ramp(t, half + hold_s, blend_s).sub_from(1.0);
                    (cosine(t - hold_s, mean_n, amplitude_n, period_s), w)
                };
                // f = P − (P − g)(1 − w)
                g.sub_from(peak).mul(&w.sub_from(1.0)).sub_from(peak)
            }
            ForceProfile::Chirp {
                mean_n,
                amplitude_n,
                start_hz,
                end_hz,
                duration_s,
                blend_s,
            } => {
                let envelope = ramp(t, 0.0, blend_s).mul(&ramp(t, duration_s - blend_s, blend_s).sub_from(1.0));
                chirp_sine(t, start_hz, end_hz, duration_s)
                    .mul(&envelope)
                    .scale(amplitude_n)
                    .add(&Jet::constant(mean_n))
            }
        };
        if held {
            Jet::constant(jet.value())
        } else {
            jet
        }
    }

    /// Checks the parameters, the force range over the whole profile, Theorem 1's
    /// condition z_f,d = ḟ_d + λ1·f_d > 0, and that the profile ends flat.
    pub fn validate(&self, min_n: f64, max_n: f64, lambda1: f64) -> Result<(), ProfileError> {
        use crate::validate::{ensure, finite, positive};
        positive("lambda1", &[lambda1])?;
        finite("force range", &[min_n, max_n])?;
        match *self {
            ForceProfile::Constant { force_n, duration_s } => {
                finite("profile.force_n", &[force_n])?;
                positive("profile.duration_s", &[duration_s])?;
            }
            ForceProfile::Ramp {
                from_n,
                to_n,
                ramp_s,
                duration_s,
            } => {
                finite("profile.from_n/to_n", &[from_n, to_n])?;
                positive("profile.ramp_s/duration_s", &[ramp_s, duration_s])?;
            }
            ForceProfile::Sine {
                mean_n,
                amplitude_n,
                period_s,
                duration_s,
            } => {
                finite("profile.mean_n/amplitude_n", &[mean_n, amplitude_n])?;
                positive("profile.period_s/duration_s", &[period_s, duration_s])?;
            }
            ForceProfile::Trapezoid {
                mean_n,
                amplitude_n,
                period_s,
                hold_s,
                blend_s,
            } => {
                finite("profile.mean_n", &[mean_n])?;
                positive(
                    "profile.amplitude_n/period_s/hold_s/blend_s",
                    &[amplitude_n, period_s, hold_s, blend_s],
                )?;
                ensure(
                    blend_s <= 0.5 * period_s,
                    "profile.blend_s",
                    blend_s,
                    "must be ≤ period_s / 2",
                )?;
            }
            ForceProfile::Chirp {
                mean_n,
                amplitude_n,
                start_hz,
                end_hz,
                duration_s,
                blend_s,
            } => {
                finite("profile.mean_n", &[mean_n])?;
                positive(
                    "profile.amplitude_n/start_hz/end_hz/duration_s/blend_s",
                    &[amplitude_n, start_hz, end_hz, duration_s, blend_s],
                )?;
                ensure(
                    blend_s <= 0.5 * duration_s,
                    "profile.blend_s",
                    blend_s,
                    "must be ≤ duration_s / 2",
                )?;
                ensure(
                    start_hz.max(end_hz) <= 20.0,
                    "profile.start_hz/end_hz",
                    start_hz.max(end_hz),
                    "must be at most 20 Hz (validation samples every millisecond)",
                )?;
            }
        }
        let duration = self.duration_s();
        ensure(
            duration <= MAX_DURATION_S,
            "profile duration",
            duration,
            "must be at most 3600 s",
        )?;
        let end_rate = self.eval(duration - 1e-9).rate();
        if end_rate.abs() > 1e-6 {
            return Err(ProfileError::NotFlatAtEnd { rate: end_rate });
        }
        // Sample densely: every profile here varies on time scales of ≥ 0.1 s.
        let n = ((duration / 1e-3).ceil() as usize).max(1);
        for i in 0..=n {
            let t_s = duration * i as f64 / n as f64;
            let jet = self.eval(t_s);
            let f = jet.value();
            if !(min_n..=max_n).contains(&f) {
                return Err(ProfileError::OutOfRange {
                    t_s,
                    value_n: f,
                    min_n,
                    max_n,
                });
            }
            let zfd = jet.rate() + lambda1 * f;
            if zfd <= 0.0 {
                return Err(ProfileError::ZfdNotPositive { t_s, value: zfd });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_operator_defaults_are_named_by_their_kind_and_valid() {
        let kinds: Vec<&str> = ForceProfile::operator_defaults()
            .iter()
            .map(ForceProfile::kind)
            .collect();
        assert_eq!(kinds, ["sine", "trapezoid", "constant", "ramp"]);
        for p in ForceProfile::operator_defaults() {
            let json = serde_json::to_value(&p).expect("json");
            assert_eq!(json["kind"], p.kind());
            assert_eq!(ForceProfile::operator_default(p.kind()), Some(p.clone()));
            p.validate(0.0, 8.0, 60.0).expect("valid");
        }
        assert_eq!(ForceProfile::operator_default("csv"), None);
    }

    fn all_profiles() -> Vec<ForceProfile> {
        vec![
            ForceProfile::Constant {
                force_n: 2.0,
                duration_s: 5.0,
            },
            ForceProfile::Ramp {
                from_n: 1.0,
                to_n: 3.0,
                ramp_s: 2.0,
                duration_s: 5.0,
            },
            ForceProfile::paper_sine(30.0),
            ForceProfile::paper_trapezoid(1.0),
            ForceProfile::Chirp {
                mean_n: 2.0,
                amplitude_n: 0.5,
                start_hz: 0.05,
                end_hz: 1.0,
                duration_s: 30.0,
                blend_s: 3.0,
            },
        ]
    }

    /// The chirp: C⁴ where its envelope starts and stops, flat at both ends, its
    /// instantaneous frequency where it should be, and Theorem 1's condition checked.
    #[test]
    fn chirp_is_c4_flat_at_its_ends_and_sweeps() {
        let p = ForceProfile::Chirp {
            mean_n: 2.0,
            amplitude_n: 0.5,
            start_hz: 0.05,
            end_hz: 1.0,
            duration_s: 30.0,
            blend_s: 3.0,
        };
        for t in [3.0, 27.0] {
            let (l, r) = (p.eval(t - 1e-9), p.eval(t + 1e-9));
            for k in 0..=JET_ORDER {
                assert!((l.0[k] - r.0[k]).abs() < 1e-5, "order {k} jumps at {t}");
            }
        }
        assert_eq!(p.eval(0.0), Jet::constant(2.0));
        assert!((p.eval(30.0).value() - 2.0).abs() < 1e-12 && p.eval(30.0 - 1e-9).rate().abs() < 1e-6);
        // Between the blends the envelope is 1: the rate's amplitude is 2π·f(t)·A.
        let t = 15.0;
        let f_hz = 0.05 + (1.0 - 0.05) * t / 30.0;
        let j = p.eval(t);
        let (x, v) = ((j.value() - 2.0) / 0.5, j.rate() / (0.5 * 2.0 * PI * f_hz));
        assert!((x * x + v * v - 1.0).abs() < 0.05, "{x} {v}");
        assert!(p.validate(0.0, 10.0, 60.0).is_ok());
        // Fast and deep with a small λ1: ḟ_d + λ1·f_d goes negative.
        let deep = ForceProfile::Chirp {
            mean_n: 1.0,
            amplitude_n: 0.9,
            start_hz: 0.5,
            end_hz: 3.0,
            duration_s: 10.0,
            blend_s: 1.0,
        };
        assert!(matches!(
            deep.validate(0.0, 10.0, 1.0),
            Err(ProfileError::ZfdNotPositive { .. })
        ));
    }

    /// Each derivative in the jet is the derivative of the one before (central differences).
    #[test]
    fn jet_derivatives_match_finite_differences() {
        let h = 1e-5;
        for p in all_profiles() {
            let d = p.duration_s();
            // Off the joins (where f⁗ has a kink and central differences lag by h·f⁽⁵⁾).
            for i in 0..400 {
                let t = d * (i as f64 + 0.37) / 400.0;
                let (a, b, c) = (p.eval(t - h), p.eval(t), p.eval(t + h));
                for k in 0..JET_ORDER {
                    let fd = (c.0[k] - a.0[k]) / (2.0 * h);
                    let scale = 1.0 + b.0[k + 1].abs();
                    assert!(
                        (fd - b.0[k + 1]).abs() < 1e-4 * scale,
                        "{p:?} t={t} order {}: fd {fd} vs {}",
                        k + 1,
                        b.0[k + 1]
                    );
                }
            }
        }
    }

    /// C⁴: at every join, derivatives of order 0..4 agree from both sides.
    #[test]
    fn trapezoid_is_c4_at_the_joins() {
        let p = ForceProfile::paper_trapezoid(1.0);
        let joins = [4.0, 5.0, 15.0, 16.0];
        for t in joins {
            let (l, r) = (p.eval(t - 1e-9), p.eval(t + 1e-9));
            for k in 0..=JET_ORDER {
                assert!(
                    (l.0[k] - r.0[k]).abs() < 1e-5,
                    "order {k} jumps at t={t}: {} vs {}",
                    l.0[k],
                    r.0[k]
                );
            }
        }
        assert!((p.eval(5.0).value() - 3.0).abs() < 1e-12);
        assert!((p.eval(10.0).value() - 3.0).abs() < 1e-12);
        assert!((p.eval(0.0).value() - 1.0).abs() < 1e-12);
        assert!((p.eval(20.0).value() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn trapezoid_never_exceeds_the_peak_and_follows_the_sine_away_from_the_blend() {
        let p = ForceProfile::paper_trapezoid(1.0);
        let sine = ForceProfile::paper_sine(30.0);
        for i in 0..=2000 {
            let t = 20.0 * i as f64 / 2000.0;
            let f = p.eval(t).value();
            assert!((1.0 - 1e-12..=3.0 + 1e-12).contains(&f));
            if t <= 4.0 {
                assert!((f - sine.eval(t).value()).abs() < 1e-12);
            }
            if t >= 16.0 {
                assert!((f - sine.eval(t - 10.0).value()).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn paper_sine_matches_its_formula() {
        let p = ForceProfile::paper_sine(30.0);
        for i in 0..100 {
            let t = 0.3 * i as f64;
            let expect = 2.0 - (PI * t / 5.0).cos();
            assert!((p.eval(t).value() - expect).abs() < 1e-12);
        }
    }

    #[test]
    fn validation_accepts_the_paper_profiles_and_rejects_bad_ones() {
        assert!(ForceProfile::paper_sine(30.0).validate(0.0, 10.0, 60.0).is_ok());
        assert!(ForceProfile::paper_trapezoid(1.0).validate(0.0, 10.0, 10.0).is_ok());
        // Ends mid-slope.
        assert!(matches!(
            ForceProfile::paper_sine(2.5).validate(0.0, 10.0, 60.0),
            Err(ProfileError::NotFlatAtEnd { .. })
        ));
        // Too strong.
        assert!(matches!(
            ForceProfile::paper_sine(30.0).validate(0.0, 2.5, 60.0),
            Err(ProfileError::OutOfRange { .. })
        ));
        // A fast, deep sine makes ḟ_d + λ1 f_d negative with a small λ1.
        let fast = ForceProfile::Sine {
            mean_n: 1.0,
            amplitude_n: 0.9,
            period_s: 1.0,
            duration_s: 10.0,
        };
        assert!(matches!(
            fast.validate(0.0, 10.0, 1.0),
            Err(ProfileError::ZfdNotPositive { .. })
        ));
        assert!(matches!(
            ForceProfile::Constant {
                force_n: f64::NAN,
                duration_s: 1.0
            }
            .validate(0.0, 10.0, 1.0),
            Err(ProfileError::BadParameter(_))
        ));
    }

    #[test]
    fn profiles_hold_outside_their_duration() {
        for p in all_profiles() {
            let end = p.eval(p.duration_s());
            let after = p.eval(p.duration_s() + 5.0);
            assert_eq!(after, Jet::constant(end.value()));
            assert_eq!(p.eval(-1.0), Jet::constant(p.eval(0.0).value()));
        }
    }

    #[test]
    fn toml_and_json_forms_round_trip() {
        for p in all_profiles() {
            let json = serde_json::to_string(&p).expect("serialize");
            let back: ForceProfile = serde_json::from_str(&json).expect("parse");
            assert_eq!(p, back);
        }
        let err = serde_json::from_str::<ForceProfile>(r#"{"kind":"sine","mean_n":2}"#);
        assert!(err.is_err());
    }
}
