//! The controller's configuration: every gain and threshold of the onboard loop.
//!
//! Defaults are the paper's Table I gains and our documented choices; `[controller]` in a
//! scenario file (see `sim/scenarios/default.toml`, the commented reference) overrides
//! any of them. Unknown keys are errors.

use crate::camera::CameraIntrinsics;
use crate::filter::{FilterParams, FilterVariant, OffsetTerm, StiffnessSign};
use crate::ibvs::IbvsGains;
use crate::kinematics::ArmGeometry;
use crate::modes::ModeParams;
use crate::position::PositionGains;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// The paper's gain table (Tables I and II use the same variables).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Gains {
    pub m_d: f64,
    pub b_d: f64,
    pub k: f64,
    pub k1: f64,
    pub k_t1: f64,
    pub k_t2: f64,
    pub k_r1: f64,
    pub k_r2: f64,
    pub k_r3: f64,
    pub lambda1: f64,
    pub lambda2: f64,
    pub lambda3: f64,
    pub epsilon: f64,
}

impl Default for Gains {
    /// Table I (reproducibility test).
    fn default() -> Self {
        Gains {
            m_d: 2.0,
            b_d: 50.0,
            k: 0.20,
            k1: 0.20,
            k_t1: 0.20,
            k_t2: 0.20,
            k_r1: 0.20,
            k_r2: 0.20,
            k_r3: 0.20,
            lambda1: 60.0,
            lambda2: 0.16,
            lambda3: 1.0e-3,
            epsilon: 0.30,
        }
    }
}

impl Gains {
    /// Table II (force-tracking comparison); λ2 and λ3 vary per run.
    pub fn table2(lambda2: f64, lambda3: f64) -> Self {
        Gains {
            k: 0.30,
            lambda1: 10.0,
            lambda2,
            lambda3,
            ..Gains::default()
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FilterConfig {
    pub variant: FilterVariant,
    pub offset: OffsetTerm,
    pub stiffness: StiffnessSign,
    /// Integration step bound (REFERENCE: Δt ≤ 5 ms).
    pub max_step_s: f64,
    /// Time constant of the dirty derivative ḟ̂ used inside sat_ε.
    pub force_rate_tau_s: f64,
    /// Bound on |s_z,d − s_z| (anti-windup for detachments, see `filter`), m.
    pub max_lead_m: f64,
}

impl Default for FilterConfig {
    fn default() -> Self {
        FilterConfig {
            variant: FilterVariant::Risate,
            offset: OffsetTerm::ZF0,
            stiffness: StiffnessSign::Consistent,
            max_step_s: 0.005,
            force_rate_tau_s: 0.03,
            max_lead_m: 0.3,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IbvsConfig {
    /// |det L_rr| below this is singular: ω_d is held.
    pub min_det_l_rr: f64,
    /// Safety bounds on the desired camera twist.
    pub max_linear_mps: f64,
    pub max_angular_radps: f64,
    /// K_t and K_r diagonals in free flight (align, approach, retreat). The paper's gains
    /// (0.2 s⁻¹) are for contact; in free flight they would take ~15 s to align.
    pub free_flight_k_t: [f64; 3],
    pub free_flight_k_r: [f64; 3],
}

impl Default for IbvsConfig {
    fn default() -> Self {
        IbvsConfig {
            free_flight_k_t: [0.6, 0.6, 0.6],
            free_flight_k_r: [0.6, 0.6, 0.6],
            min_det_l_rr: 1e-4,
            max_linear_mps: 0.3,
            max_angular_radps: 0.5,
        }
    }
}

/// What the controller knows of the target before touching it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TargetConfig {
    /// Diagonal of the marker rectangle, m: the provisional scale C* before first
    /// contact (then s_z is the metric depth of the markers for a parallel view).
    pub marker_diagonal_m: f64,
    /// s_r,d: zero for a rectangle (paper Sec. IV-A, "known" configuration).
    pub s_r_desired: [f64; 3],
    /// s_t,d(1:2) during align and approach: where the marker centroid should sit, m.
    pub centroid_desired_m: [f64; 2],
}

impl Default for TargetConfig {
    fn default() -> Self {
        TargetConfig {
            marker_diagonal_m: 0.198,
            s_r_desired: [0.0; 3],
            centroid_desired_m: [0.0, 0.0],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PositionConfig {
    pub kp: [f64; 3],
    pub kv: [f64; 3],
    /// Share of ṗ_Ib,d fed forward (0: track the integrated p_Ib,d only, as the paper).
    pub velocity_feedforward: f64,
    pub dob_tau_s: f64,
    pub dob_a1: f64,
    pub dob_a0: f64,
    /// The attitude loop's lag in the observer's nominal model, s.
    pub attitude_lag_s: f64,
    pub max_disturbance_mps2: f64,
    pub nominal_mass_kg: f64,
    pub max_thrust_n: f64,
    pub max_tilt_deg: f64,
    pub max_accel_mps2: f64,
    /// Bound on the integrated velocity setpoint ṗ_Ib,d, m/s.
    pub max_speed_mps: f64,
    /// The position setpoint is kept within this distance of the vehicle, m (no wind-up
    /// when the vehicle cannot follow).
    pub max_position_error_m: f64,
}

impl Default for PositionConfig {
    fn default() -> Self {
        PositionConfig {
            kp: [1.2, 1.2, 6.0],
            kv: [2.2, 2.2, 5.0],
            velocity_feedforward: 0.0,
            dob_tau_s: 0.7,
            dob_a1: 2.0,
            dob_a0: 1.0,
            attitude_lag_s: 0.15,
            max_disturbance_mps2: 4.0,
            nominal_mass_kg: 2.8,
            max_thrust_n: 60.0,
            max_tilt_deg: 25.0,
            max_accel_mps2: 4.0,
            max_speed_mps: 0.5,
            max_position_error_m: 0.3,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModesConfig {
    /// Camera depth s_z,d to align at and retreat to, m.
    pub standoff_m: f64,
    /// ṡ_z,d during approach (REFERENCE: ≤ 5 cm/s), m/s.
    pub approach_speed_mps: f64,
    /// Give up the approach this far past the expected contact depth l_cee, m.
    pub approach_overtravel_m: f64,
    pub retreat_speed_mps: f64,
    /// Blind retreat (features lost in contact): back off this far along the optical axis.
    pub blind_retreat_m: f64,
    pub contact_threshold_n: f64,
    pub contact_debounce_s: f64,
    pub release_threshold_n: f64,
    pub max_detach_s: f64,
    pub force_limit_n: f64,
    /// Aligned: |e_s,r|∞ below this (rad) and |e_s,t|∞ below `aligned_trans_tol_m`.
    pub aligned_rot_tol_rad: f64,
    pub aligned_trans_tol_m: f64,
    pub aligned_dwell_s: f64,
    /// Features older than this are stale (feature loss), s.
    pub feature_timeout_s: f64,
    /// Advance align → approach and track → retreat by themselves.
    pub auto_advance: bool,
}

impl Default for ModesConfig {
    fn default() -> Self {
        ModesConfig {
            standoff_m: 0.5,
            approach_speed_mps: 0.05,
            approach_overtravel_m: 0.1,
            retreat_speed_mps: 0.05,
            blind_retreat_m: 0.2,
            contact_threshold_n: 0.3,
            contact_debounce_s: 0.015,
            release_threshold_n: 0.1,
            max_detach_s: 2.0,
            force_limit_n: 8.0,
            aligned_rot_tol_rad: 0.03,
            aligned_trans_tol_m: 0.02,
            aligned_dwell_s: 1.0,
            feature_timeout_s: 0.25,
            auto_advance: true,
        }
    }
}

/// Where the yaw rate comes from (paper Sec. VI-B: the operator).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum YawSource {
    /// The operator's yaw-rate command (the paper's choice).
    #[default]
    Operator,
    /// φ̇_d3 from eq. 13 (aligns the heading with the surface normal by itself).
    Ibvs,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JointLimits {
    pub roll_deg: [f64; 2],
    pub pitch_deg: [f64; 2],
}

impl Default for JointLimits {
    fn default() -> Self {
        JointLimits {
            roll_deg: [-45.0, 45.0],
            pitch_deg: [-60.0, 60.0],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    pub gains: Gains,
    pub filter: FilterConfig,
    pub ibvs: IbvsConfig,
    pub target: TargetConfig,
    /// The intrinsics the agent believes (calibration).
    pub camera: CameraIntrinsics,
    /// The arm geometry the agent believes.
    pub arm: ArmGeometry,
    pub joints: JointLimits,
    pub position: PositionConfig,
    pub modes: ModesConfig,
    pub yaw: YawSource,
}

/// A configuration value that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("controller.{key} = {value}: {expected}")]
pub struct ConfigError {
    pub key: &'static str,
    pub value: String,
    pub expected: &'static str,
}

impl ControllerConfig {
    pub fn filter_params(&self) -> FilterParams {
        let g = &self.gains;
        FilterParams {
            m_d: g.m_d,
            b_d: g.b_d,
            k: g.k,
            k1: g.k1,
            lambda1: g.lambda1,
            lambda2: g.lambda2,
            lambda3: g.lambda3,
            epsilon: g.epsilon,
            variant: self.filter.variant,
            offset: self.filter.offset,
            stiffness: self.filter.stiffness,
            max_step_s: self.filter.max_step_s,
            max_lead_m: self.filter.max_lead_m,
        }
    }

    /// IBVS gains in contact: the paper's K_t = diag(k_t1, k_t2, k1), K_r.
    pub fn ibvs_gains(&self) -> IbvsGains {
        let g = &self.gains;
        IbvsGains {
            k_t: Vector3::new(g.k_t1, g.k_t2, g.k1),
            k_r: Vector3::new(g.k_r1, g.k_r2, g.k_r3),
            min_det: self.ibvs.min_det_l_rr,
        }
    }

    /// IBVS gains in free flight.
    pub fn free_flight_ibvs_gains(&self) -> IbvsGains {
        IbvsGains {
            k_t: Vector3::from(self.ibvs.free_flight_k_t),
            k_r: Vector3::from(self.ibvs.free_flight_k_r),
            min_det: self.ibvs.min_det_l_rr,
        }
    }

    pub fn position_gains(&self) -> PositionGains {
        let p = &self.position;
        PositionGains {
            kp: Vector3::from(p.kp),
            kv: Vector3::from(p.kv),
            velocity_feedforward: p.velocity_feedforward,
            dob_tau_s: p.dob_tau_s,
            dob_a1: p.dob_a1,
            dob_a0: p.dob_a0,
            attitude_lag_s: p.attitude_lag_s,
            max_disturbance_mps2: p.max_disturbance_mps2,
            nominal_mass_kg: p.nominal_mass_kg,
            max_thrust_n: p.max_thrust_n,
            max_tilt_rad: p.max_tilt_deg.to_radians(),
            max_accel_mps2: p.max_accel_mps2,
        }
    }

    pub fn mode_params(&self) -> ModeParams {
        let m = &self.modes;
        ModeParams {
            aligned_dwell_s: m.aligned_dwell_s,
            contact_threshold_n: m.contact_threshold_n,
            contact_debounce_s: m.contact_debounce_s,
            release_threshold_n: m.release_threshold_n,
            max_detach_s: m.max_detach_s,
            force_limit_n: m.force_limit_n,
            auto_advance: m.auto_advance,
        }
    }

    /// Checks every value the loop divides by, integrates with, or relies on.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn positive(key: &'static str, v: f64) -> Result<(), ConfigError> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(ConfigError {
                    key,
                    value: v.to_string(),
                    expected: "must be finite and > 0",
                })
            }
        }
        fn non_negative(key: &'static str, v: f64) -> Result<(), ConfigError> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(ConfigError {
                    key,
                    value: v.to_string(),
                    expected: "must be finite and ≥ 0",
                })
            }
        }
        let g = &self.gains;
        positive("gains.m_d", g.m_d)?;
        positive("gains.b_d", g.b_d)?;
        positive("gains.k", g.k)?;
        positive("gains.k1", g.k1)?;
        positive("gains.k_t1", g.k_t1)?;
        positive("gains.k_t2", g.k_t2)?;
        positive("gains.k_r1", g.k_r1)?;
        positive("gains.k_r2", g.k_r2)?;
        positive("gains.k_r3", g.k_r3)?;
        positive("gains.lambda1", g.lambda1)?;
        non_negative("gains.lambda2", g.lambda2)?;
        non_negative("gains.lambda3", g.lambda3)?;
        positive("gains.epsilon", g.epsilon)?;
        positive("filter.max_step_s", self.filter.max_step_s)?;
        positive("filter.force_rate_tau_s", self.filter.force_rate_tau_s)?;
        positive("filter.max_lead_m", self.filter.max_lead_m)?;
        positive("ibvs.min_det_l_rr", self.ibvs.min_det_l_rr)?;
        positive("ibvs.max_linear_mps", self.ibvs.max_linear_mps)?;
        positive("ibvs.max_angular_radps", self.ibvs.max_angular_radps)?;
        for x in self.ibvs.free_flight_k_t.iter().chain(&self.ibvs.free_flight_k_r) {
            positive("ibvs.free_flight_k_t/k_r", *x)?;
        }
        positive("target.marker_diagonal_m", self.target.marker_diagonal_m)?;
        self.camera.validate().map_err(|e| ConfigError {
            key: "camera",
            value: e,
            expected: "positive focal lengths, finite centre, |distortion| < 1",
        })?;
        positive("arm (l_cee)", self.arm.l_cee())?;
        let p = &self.position;
        for (key, v) in [("position.kp", p.kp), ("position.kv", p.kv)] {
            for x in v {
                positive(key, x)?;
            }
        }
        if !(0.0..=1.0).contains(&p.velocity_feedforward) {
            return Err(ConfigError {
                key: "position.velocity_feedforward",
                value: p.velocity_feedforward.to_string(),
                expected: "must be in [0, 1]",
            });
        }
        positive("position.dob_tau_s", p.dob_tau_s)?;
        positive("position.dob_a1", p.dob_a1)?;
        positive("position.dob_a0", p.dob_a0)?;
        non_negative("position.attitude_lag_s", p.attitude_lag_s)?;
        non_negative("position.max_disturbance_mps2", p.max_disturbance_mps2)?;
        positive("position.nominal_mass_kg", p.nominal_mass_kg)?;
        positive("position.max_thrust_n", p.max_thrust_n)?;
        positive("position.max_tilt_deg", p.max_tilt_deg)?;
        if p.max_tilt_deg >= 60.0 {
            return Err(ConfigError {
                key: "position.max_tilt_deg",
                value: p.max_tilt_deg.to_string(),
                expected: "must be < 60",
            });
        }
        positive("position.max_accel_mps2", p.max_accel_mps2)?;
        positive("position.max_speed_mps", p.max_speed_mps)?;
        positive("position.max_position_error_m", p.max_position_error_m)?;
        let m = &self.modes;
        positive("modes.standoff_m", m.standoff_m)?;
        if m.standoff_m <= self.arm.l_cee() {
            return Err(ConfigError {
                key: "modes.standoff_m",
                value: m.standoff_m.to_string(),
                expected: "must exceed l_cee (the contact depth of the camera)",
            });
        }
        positive("modes.approach_speed_mps", m.approach_speed_mps)?;
        positive("modes.approach_overtravel_m", m.approach_overtravel_m)?;
        positive("modes.retreat_speed_mps", m.retreat_speed_mps)?;
        positive("modes.blind_retreat_m", m.blind_retreat_m)?;
        positive("modes.contact_threshold_n", m.contact_threshold_n)?;
        non_negative("modes.contact_debounce_s", m.contact_debounce_s)?;
        non_negative("modes.release_threshold_n", m.release_threshold_n)?;
        if m.release_threshold_n >= m.contact_threshold_n {
            return Err(ConfigError {
                key: "modes.release_threshold_n",
                value: m.release_threshold_n.to_string(),
                expected: "must be below modes.contact_threshold_n (hysteresis)",
            });
        }
        positive("modes.max_detach_s", m.max_detach_s)?;
        positive("modes.force_limit_n", m.force_limit_n)?;
        positive("modes.aligned_rot_tol_rad", m.aligned_rot_tol_rad)?;
        positive("modes.aligned_trans_tol_m", m.aligned_trans_tol_m)?;
        non_negative("modes.aligned_dwell_s", m.aligned_dwell_s)?;
        positive("modes.feature_timeout_s", m.feature_timeout_s)?;
        for (key, [lo, hi]) in [
            ("joints.roll_deg", self.joints.roll_deg),
            ("joints.pitch_deg", self.joints.pitch_deg),
        ] {
            if !(lo.is_finite() && hi.is_finite() && lo < 0.0 && hi > 0.0) {
                return Err(ConfigError {
                    key,
                    value: format!("[{lo}, {hi}]"),
                    expected: "must be [lo < 0, hi > 0]",
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip_through_toml() {
        let c = ControllerConfig::default();
        c.validate().expect("defaults valid");
        let text = toml::to_string(&c).expect("serialize");
        let back: ControllerConfig = toml::from_str(&text).expect("parse");
        assert_eq!(back, c);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors() {
        assert!(toml::from_str::<ControllerConfig>("[gains]\nlambda4 = 1.0").is_err());
        let c: ControllerConfig = toml::from_str("[gains]\nm_d = -1.0").expect("parses");
        let err = c.validate().expect_err("negative mass");
        assert_eq!(err.key, "gains.m_d");
        let c: ControllerConfig = toml::from_str("[modes]\nstandoff_m = 0.2").expect("parses");
        assert_eq!(c.validate().expect_err("inside l_cee").key, "modes.standoff_m");
    }
}
