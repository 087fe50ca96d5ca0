//! aerotouch-ground: the operator station.
//!
//! - here: the force profiles an operator streams (the paper's sine and smoothed
//!   trapezoid, constant, ramp), checked the way the agent will (range, C⁴ ends,
//!   Theorem 1's z_f,d > 0) and previewed with their derivatives; live input is shaped to
//!   C⁴ ([`shaping`]);
//! - [`station`]: the Zenoh link to one vehicle (mode commands, the f_d stream, telemetry);
//!   [`fleet`]: one session and identity for several, found by their liveliness;
//! - [`fly`]: one profile through contact, scored; [`demo`]: the whole system on this host;
//! - [`viewer`]: the live Rerun recording; [`panel`]: the web panel's server;
//! - [`keys`]: the deployment's certificates (`aerotouch-ground keys`).

pub mod demo;
pub mod fleet;
pub mod fly;
pub mod gamepad;
pub mod haptic;
#[cfg(feature = "inverse3")]
pub mod inverse3;
pub mod keys;
pub mod panel;
pub mod station;
pub mod viewer;

/// Live input shaped to C⁴ (in proto: the agent's ramp-down uses the same shaper).
pub use aerotouch_proto::shaping;

use aerotouch_proto::{ForceProfile, ProfileError};

/// What a profile looks like, as the agent will see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileSummary {
    pub duration_s: f64,
    pub min_n: f64,
    pub max_n: f64,
    /// Largest |dⁿf/dtⁿ| for n = 1..4.
    pub max_abs_derivative: [f64; 4],
    /// Smallest z_f,d = ḟ_d + λ1·f_d over the profile.
    pub min_z_fd: f64,
}

/// Samples `profile` every `1/rate_hz` seconds, lazily: rows of (t, f, ḟ, f̈, f⃛, f⁗, z_f,d).
pub fn samples(profile: &ForceProfile, rate_hz: f64, lambda1: f64) -> impl Iterator<Item = [f64; 7]> + '_ {
    let n = (profile.duration_s() * rate_hz).round() as usize;
    (0..=n).map(move |i| {
        let t = i as f64 / rate_hz;
        let j = profile.eval(t).0;
        [t, j[0], j[1], j[2], j[3], j[4], j[1] + lambda1 * j[0]]
    })
}

/// Checks the profile as the agent would (force range [0, max_force_n], flat end, z_f,d > 0)
/// and summarizes it.
pub fn check(profile: &ForceProfile, max_force_n: f64, lambda1: f64) -> Result<ProfileSummary, ProfileError> {
    profile.validate(0.0, max_force_n, lambda1)?;
    let mut s = ProfileSummary {
        duration_s: profile.duration_s(),
        min_n: f64::INFINITY,
        max_n: f64::NEG_INFINITY,
        max_abs_derivative: [0.0; 4],
        min_z_fd: f64::INFINITY,
    };
    for r in samples(profile, 1000.0, lambda1) {
        s.min_n = s.min_n.min(r[1]);
        s.max_n = s.max_n.max(r[1]);
        for k in 0..4 {
            s.max_abs_derivative[k] = s.max_abs_derivative[k].max(r[2 + k].abs());
        }
        s.min_z_fd = s.min_z_fd.min(r[6]);
    }
    Ok(s)
}

/// Reads a table of force targets: one `t_s,f_n` row per line (a header line and `#`
/// comments allowed), times strictly increasing from ≥ 0, forces in [0, max].
pub fn parse_targets(text: &str, max_force_n: f64) -> Result<Vec<(f64, f64)>, String> {
    let mut rows: Vec<(f64, f64)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let parts: Vec<&str> = line.split(',').map(str::trim).collect();
        let parsed = match parts[..] {
            [t, f] => t.parse::<f64>().ok().zip(f.parse::<f64>().ok()),
            _ => None,
        };
        let Some((t, f)) = parsed else {
            if rows.is_empty() && i == 0 {
                continue; // a header
            }
            return Err(format!("line {}: `{line}` is not `t_s,f_n`", i + 1));
        };
        if !(t.is_finite() && t >= 0.0) || rows.last().is_some_and(|r| t <= r.0) {
            return Err(format!(
                "line {}: time {t} must be ≥ 0 and after the previous row",
                i + 1
            ));
        }
        if !(f.is_finite() && (0.0..=max_force_n).contains(&f)) {
            return Err(format!("line {}: force {f} N must be in [0, {max_force_n}]", i + 1));
        }
        rows.push((t, f));
    }
    if rows.is_empty() {
        return Err("no rows".into());
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    #[test]
    fn target_tables_are_checked() {
        let rows = super::parse_targets("t_s,f_n\n0,1\n# c\n2.5, 3\n", 8.0).expect("valid");
        assert_eq!(rows, vec![(0.0, 1.0), (2.5, 3.0)]);
        for bad in ["0,1\n0,2", "0,9", "0,x", "-1,1", "", "0,1,2"] {
            assert!(super::parse_targets(bad, 8.0).is_err(), "{bad:?}");
        }
    }

    use super::*;

    #[test]
    fn paper_sine_summary() {
        let s = check(&ForceProfile::paper_sine(30.0), 8.0, 60.0).expect("valid");
        assert!((s.min_n - 1.0).abs() < 1e-9 && (s.max_n - 3.0).abs() < 1e-6);
        // |ḟ| ≤ A·ω = π/5.
        assert!((s.max_abs_derivative[0] - std::f64::consts::PI / 5.0).abs() < 1e-4);
        assert!(s.min_z_fd > 59.0);
    }

    #[test]
    fn samples_cover_the_profile() {
        let rows: Vec<_> = samples(&ForceProfile::paper_trapezoid(1.0), 10.0, 10.0).collect();
        assert_eq!(rows.len(), 201);
        assert_eq!(rows[0][0], 0.0);
        assert!((rows[200][0] - 20.0).abs() < 1e-12);
        assert!((rows[100][1] - 3.0).abs() < 1e-12, "held at the peak mid-way");
    }

    #[test]
    fn bad_profiles_are_rejected() {
        assert!(matches!(
            check(&ForceProfile::paper_sine(2.5), 8.0, 60.0),
            Err(ProfileError::NotFlatAtEnd { .. })
        ));
        assert!(matches!(
            check(&ForceProfile::paper_sine(30.0), 2.0, 60.0),
            Err(ProfileError::OutOfRange { .. })
        ));
        for lambda1 in [0.0, -1.0, f64::NAN] {
            let e = check(&ForceProfile::paper_sine(30.0), 8.0, lambda1).expect_err("bad λ1");
            assert!(e.to_string().contains("lambda1"), "{e}");
        }
    }
}
