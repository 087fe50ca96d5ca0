//! Wind: a steady mean and Dryden turbulence, seeded. The air's velocity acts on the vehicle
//! through its linear drag (`world.vehicle.drag_nspm`: rotor drag, linear in the airspeed),
//! F = c·(v_air − v).
//!
//! The turbulence is Dryden's (MIL-F-8785C, MIL-HDBK-1797), frozen in the air and carried
//! past the vehicle at the mean wind's speed V (Taylor's hypothesis; at least 1 m/s, so that a
//! calm with gusts still has a time scale). In the wind's own axes (u along the mean wind
//! horizontally, v across it, w vertical), with T = L/V:
//!
//! - u: H(s) = 1/(1 + T·s), a first-order process, sampled exactly;
//! - v, w: H(s) = (1 + √3·T·s)/(1 + T·s)², two first-order stages x1, x2 and y = √3·x1 +
//!   (1 − √3)·x2 (so y = x2 + √3·T·ẋ2), Euler–Maruyama at the physics rate (T ≥ 100 steps).
//!
//! Each is scaled so that its stationary standard deviation is exactly σ: a unit white noise
//! through (1 + a·s)/(1 + T·s)² has variance (1 + a²/T²)/(4T), 1/T for a = √3·T, so the
//! input gain is σ·√T; the first-order stage's is σ·√(2/T).

use crate::rng::Rng;
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// `[world.wind]`: none by default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WindConfig {
    /// The mean wind: the air's velocity, world ENU, m/s ([−3, 0, 0] blows toward −x).
    pub mean_mps: [f64; 3],
    /// Turbulence intensities σ_u, σ_v, σ_w (along the mean wind, across it, vertical), m/s.
    /// MIL-F-8785C's low-altitude model with the mean wind as W20 gives σ_w = 0.1·W20 and
    /// σ_u = σ_v = σ_w/(0.177 + 0.000823·h)^0.4 (h in feet): 0.59, 0.59, 0.30 m/s at 3 m/s.
    pub sigma_mps: [f64; 3],
    /// Turbulence scale lengths L_u, L_v, L_w, m. The default is the same model's at its
    /// lowest altitude, h = 10 ft: L_w = h = 3.05 m, L_u = L_v = h/(0.177 + 0.000823·h)^1.2
    /// = 23.0 m.
    pub scale_m: [f64; 3],
}

impl Default for WindConfig {
    fn default() -> Self {
        WindConfig {
            mean_mps: [0.0; 3],
            sigma_mps: [0.0; 3],
            scale_m: [23.0, 23.0, 3.05],
        }
    }
}

/// The slowest the frozen turbulence passes the vehicle, m/s.
const MIN_ADVECTION_MPS: f64 = 1.0;

impl WindConfig {
    /// Finite, non-negative intensities, positive scales; `Err` names the key.
    pub fn validate(&self, physics_dt_s: f64) -> Result<(), aerotouch_proto::validate::Invalid> {
        use aerotouch_proto::validate::{ensure, finite, non_negative, positive};
        finite("world.wind.mean_mps", &self.mean_mps)?;
        non_negative("world.wind.sigma_mps", &self.sigma_mps)?;
        positive("world.wind.scale_m", &self.scale_m)?;
        let shortest = self.scale_m.iter().copied().fold(f64::INFINITY, f64::min) / self.advection_mps();
        ensure(
            shortest >= 100.0 * physics_dt_s,
            "world.wind.scale_m",
            format!("{:?}", self.scale_m),
            "each L/V must span at least 100 physics steps",
        )
    }

    fn advection_mps(&self) -> f64 {
        Vector3::from(self.mean_mps).norm().max(MIN_ADVECTION_MPS)
    }

    /// World from wind axes (columns u, v, w): u along the mean wind's horizontal part
    /// (+x in a calm), w up.
    fn axes(&self) -> Matrix3<f64> {
        let horizontal = Vector3::new(self.mean_mps[0], self.mean_mps[1], 0.0);
        let u = horizontal.try_normalize(1e-9).unwrap_or_else(Vector3::x);
        let w = Vector3::z();
        Matrix3::from_columns(&[u, w.cross(&u), w])
    }
}

/// The wind's state: the mean, and the turbulence's filter states.
#[derive(Debug, Clone)]
pub struct Wind {
    cfg: WindConfig,
    axes: Matrix3<f64>,
    rng: Rng,
    /// u's state, and (x1, x2) for v and w.
    u: f64,
    vw: [(f64, f64); 2],
}

impl Wind {
    /// Starts in the stationary distribution (the first sample is as likely as any later).
    pub fn new(cfg: WindConfig, seed: u64) -> Self {
        let mut rng = Rng::stream(seed, "wind");
        let v = cfg.advection_mps();
        let mut vw = [(0.0, 0.0); 2];
        for (i, state) in vw.iter_mut().enumerate() {
            let (sigma, t) = (cfg.sigma_mps[i + 1], cfg.scale_m[i + 1] / v);
            // x1 = k/(1 + Ts)·η has variance k²/(2T); x2 = x1/(1 + Ts): var k²/(4T), and
            // cov(x1, x2) = k²/(4T). Drawn jointly.
            let k = sigma * t.sqrt();
            let (z1, z2) = (rng.normal(), rng.normal());
            let x1 = k / (2.0 * t).sqrt() * z1;
            // x2 = x1/2 + an independent part of variance k²/(4T) − k²/(8T) = k²/(8T).
            let x2 = 0.5 * x1 + k / (8.0 * t).sqrt() * z2;
            *state = (x1, x2);
        }
        let u = cfg.sigma_mps[0] * rng.normal();
        Wind {
            axes: cfg.axes(),
            cfg,
            rng,
            u,
            vw,
        }
    }

    pub fn config(&self) -> &WindConfig {
        &self.cfg
    }

    /// The air's velocity now, world, m/s.
    pub fn velocity_mps(&self) -> Vector3<f64> {
        let s3 = 3f64.sqrt();
        let gust = Vector3::new(
            self.u,
            s3 * self.vw[0].0 + (1.0 - s3) * self.vw[0].1,
            s3 * self.vw[1].0 + (1.0 - s3) * self.vw[1].1,
        );
        Vector3::from(self.cfg.mean_mps) + self.axes * gust
    }

    /// Advances the turbulence by `dt`. A calm (all σ zero) draws nothing.
    pub fn step(&mut self, dt: f64) {
        if self.cfg.sigma_mps.iter().all(|s| *s == 0.0) {
            return;
        }
        let v = self.cfg.advection_mps();
        let t_u = self.cfg.scale_m[0] / v;
        let a = (-dt / t_u).exp();
        self.u = a * self.u + self.cfg.sigma_mps[0] * (1.0 - a * a).sqrt() * self.rng.normal();
        for (i, (x1, x2)) in self.vw.iter_mut().enumerate() {
            let (sigma, t) = (self.cfg.sigma_mps[i + 1], self.cfg.scale_m[i + 1] / v);
            let k = sigma * t.sqrt();
            let x1_next = *x1 + (-*x1 * dt + k * dt.sqrt() * self.rng.normal()) / t;
            *x2 += (*x1 - *x2) * dt / t;
            *x1 = x1_next;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gusty() -> WindConfig {
        WindConfig {
            mean_mps: [-3.0, 0.0, 0.0],
            sigma_mps: [0.59, 0.59, 0.30],
            ..WindConfig::default()
        }
    }

    /// Each component's standard deviation is its σ and its correlation time is Dryden's:
    /// u's autocorrelation at lag T is e^−1; v's and w's, (1 − τ/(2T))·e^(−τ/T) at τ = T: e^−1/2.
    #[test]
    fn dryden_statistics() {
        let cfg = WindConfig {
            scale_m: [3.0, 3.0, 3.0],
            ..gusty()
        };
        let dt = 0.001;
        let mut wind = Wind::new(cfg, 7);
        let t = 3.0 / 3.0;
        let lag = (t / dt) as usize;
        let n = 2_000_000;
        let mut samples: Vec<Vector3<f64>> = Vec::with_capacity(n);
        for _ in 0..n {
            wind.step(dt);
            // Back into wind axes, the mean taken out.
            samples.push(wind.axes.transpose() * (wind.velocity_mps() - Vector3::from(cfg.mean_mps)));
        }
        for axis in 0..3 {
            let x: Vec<f64> = samples.iter().map(|s| s[axis]).collect();
            let var = x.iter().map(|v| v * v).sum::<f64>() / n as f64;
            let cov = x.iter().zip(&x[lag..]).map(|(a, b)| a * b).sum::<f64>() / (n - lag) as f64;
            let sigma = cfg.sigma_mps[axis];
            let rho = cov / var;
            let expected = if axis == 0 { (-1f64).exp() } else { 0.5 * (-1f64).exp() };
            // 2000 s of a process with T = 1 s: about 1000 independent stretches, ±5 %.
            assert!(
                (var.sqrt() / sigma - 1.0).abs() < 0.06,
                "axis {axis}: σ {} vs {sigma}",
                var.sqrt()
            );
            assert!(
                (rho - expected).abs() < 0.05,
                "axis {axis}: ρ(T) {rho:.3} vs {expected:.3}"
            );
        }
    }

    #[test]
    fn a_calm_is_still_and_the_same_seed_blows_the_same() {
        let mut calm = Wind::new(WindConfig::default(), 1);
        calm.step(0.001);
        assert_eq!(calm.velocity_mps(), Vector3::zeros());
        let steady = WindConfig {
            mean_mps: [1.0, 2.0, 0.0],
            ..WindConfig::default()
        };
        let mut w = Wind::new(steady, 1);
        w.step(0.001);
        assert_eq!(w.velocity_mps(), Vector3::new(1.0, 2.0, 0.0));
        let (mut a, mut b, mut c) = (Wind::new(gusty(), 5), Wind::new(gusty(), 5), Wind::new(gusty(), 6));
        for _ in 0..1000 {
            a.step(0.001);
            b.step(0.001);
            c.step(0.001);
        }
        assert_eq!(a.velocity_mps(), b.velocity_mps());
        assert_ne!(a.velocity_mps(), c.velocity_mps());
    }

    #[test]
    fn the_wind_axes_follow_the_mean_wind() {
        let cfg = WindConfig {
            mean_mps: [0.0, 3.0, 0.0],
            sigma_mps: [1.0, 0.0, 0.0],
            ..WindConfig::default()
        };
        let mut w = Wind::new(cfg, 3);
        for _ in 0..100 {
            w.step(0.001);
            let gust = w.velocity_mps() - Vector3::new(0.0, 3.0, 0.0);
            assert!(gust.x.abs() < 1e-12 && gust.z.abs() < 1e-12, "{gust}");
        }
        assert!(WindConfig {
            scale_m: [0.01, 3.0, 3.0],
            ..cfg
        }
        .validate(0.001)
        .is_err());
        assert!(cfg.validate(0.001).is_ok());
    }
}
