//! The controller's configuration: every gain and threshold of the onboard loop.
//!
//! Defaults are the paper's Table I gains and our documented choices; `[controller]` in a
//! scenario file (see `sim/scenarios/default.toml`, the commented reference) overrides
//! any of them. Unknown keys are errors.

use crate::filter::{FilterParams, FilterVariant, OffsetTerm, StiffnessSign};
use crate::ibvs::IbvsGains;
use crate::modes::ModesConfig;
use crate::position::PositionGains;
use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_model::kinematics::ArmGeometry;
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
    /// Integration step bound (docs/control-law.md: Δt ≤ 5 ms).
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
            offset: OffsetTerm::None,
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

/// Where the yaw rate comes from (paper Sec. VI-B: the operator).
///
/// The arm has no yaw joint, so a board that does not face the vehicle can only be
/// squared by turning the vehicle: with the operator's yaw alone (the paper's choice) a
/// board yawed 15° is never aligned (docs/results.md, "Align on a yawed board").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum YawSource {
    /// φ̇_d3 from eq. 13 while the operator commands no yaw rate; the operator's command
    /// whenever it is not zero.
    #[default]
    Auto,
    /// The operator's yaw-rate command only (the paper's choice).
    Operator,
    /// φ̇_d3 from eq. 13 (aligns the heading with the surface normal by itself).
    Ibvs,
}

/// How the contact force is made in track.
///
/// The paper's loop makes it through the image alone: the filter moves s_z,d, IBVS turns
/// that into a velocity, the vehicle integrates it into p_Ib,d, and the position
/// controller's disturbance observer treats the contact reaction as a disturbance to
/// reject. That assumes a stiff position source; this vehicle is not one (a soft position
/// loop, an observer that rejects the reaction only below 1/τ, an attitude loop that the
/// contact moment deflects), so the force lags f_d and overshoots it, and on the steepest
/// boards the tool leaves the surface (docs/results.md: Table III beside the literal loop,
/// "Sensitivity: the board's tilt" and the frequency response, both paths).
///
/// `Feedforward` (the default) tells the position controller what the force sensor
/// already knows: the measured reaction along the tool axis is a known force to its
/// observer (not a disturbance to fight), and f_d is fed forward as the acceleration the
/// vehicle needs to push with it, through the inverse of the nominal attitude lag,
/// a_ff = n_f·(f_d + τ_a·ḟ_d)/m_n (blended in from nothing over
/// `modes.touchdown_blend_s` after contact); and the contact moment's pitching of the vehicle,
/// which tilts the thrust against the surface until the flight controller's integrator
/// removes it, is read from the measured attitude and compensated (the thrust-direction
/// channel, control/src/position.rs). The filter → IBVS → p_d chain stays and corrects
/// what the model gets wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForcePath {
    /// The paper's loop as printed (Sec. V–VI): force through s_z,d and p_Ib,d only.
    Paper,
    /// The paper's loop plus the measured reaction, the f_d feed-forward and the position
    /// controller's thrust-direction channel (`controller.position.thrust_direction_tau_s`).
    #[default]
    Feedforward,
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
    pub position: PositionGains,
    pub modes: ModesConfig,
    pub yaw: YawSource,
    pub force_path: ForcePath,
    /// The feature extractor's thresholds (the board it looks for is the world's).
    pub vision: aerotouch_model::vision::VisionConfig,
}

/// A configuration value that cannot work (keys are full: `controller.gains.m_d`).
pub type ConfigError = aerotouch_proto::validate::Invalid;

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

    /// Checks every value the loop divides by, integrates with, or relies on.
    pub fn validate(&self) -> Result<(), ConfigError> {
        use aerotouch_proto::validate::{ensure, finite, non_negative, positive, symmetric_range};
        let g = &self.gains;
        for (key, v) in [
            ("controller.gains.m_d", g.m_d),
            ("controller.gains.b_d", g.b_d),
            ("controller.gains.k", g.k),
            ("controller.gains.k1", g.k1),
            ("controller.gains.k_t1", g.k_t1),
            ("controller.gains.k_t2", g.k_t2),
            ("controller.gains.k_r1", g.k_r1),
            ("controller.gains.k_r2", g.k_r2),
            ("controller.gains.k_r3", g.k_r3),
            ("controller.gains.lambda1", g.lambda1),
            ("controller.gains.epsilon", g.epsilon),
            ("controller.filter.max_step_s", self.filter.max_step_s),
            ("controller.filter.force_rate_tau_s", self.filter.force_rate_tau_s),
            ("controller.filter.max_lead_m", self.filter.max_lead_m),
            ("controller.ibvs.min_det_l_rr", self.ibvs.min_det_l_rr),
            ("controller.ibvs.max_linear_mps", self.ibvs.max_linear_mps),
            ("controller.ibvs.max_angular_radps", self.ibvs.max_angular_radps),
            ("controller.target.marker_diagonal_m", self.target.marker_diagonal_m),
        ] {
            positive(key, &[v])?;
        }
        ensure(
            self.filter.max_step_s >= 1e-4,
            "controller.filter.max_step_s",
            self.filter.max_step_s,
            "must be at least 0.1 ms",
        )?;
        finite("controller.target.s_r_desired", &self.target.s_r_desired)?;
        finite("controller.target.centroid_desired_m", &self.target.centroid_desired_m)?;
        self.arm.validate("controller.arm")?;
        non_negative("controller.gains.lambda2", &[g.lambda2])?;
        non_negative("controller.gains.lambda3", &[g.lambda3])?;
        positive("controller.ibvs.free_flight_k_t", &self.ibvs.free_flight_k_t)?;
        positive("controller.ibvs.free_flight_k_r", &self.ibvs.free_flight_k_r)?;
        self.camera.validate().map_err(|e| {
            ConfigError::new(
                "controller.camera",
                e,
                "positive focal lengths, finite centre, |distortion| < 1",
            )
        })?;
        let p = &self.position;
        positive("controller.position.kp", &p.kp)?;
        positive("controller.position.kv", &p.kv)?;
        for (key, v) in [
            ("controller.position.dob_tau_s", p.dob_tau_s),
            ("controller.position.dob_a1", p.dob_a1),
            ("controller.position.dob_a0", p.dob_a0),
            ("controller.position.nominal_mass_kg", p.nominal_mass_kg),
            ("controller.position.max_thrust_n", p.max_thrust_n),
            ("controller.position.max_tilt_deg", p.max_tilt_deg),
            ("controller.position.max_accel_mps2", p.max_accel_mps2),
            ("controller.position.max_speed_mps", p.max_speed_mps),
            ("controller.position.max_position_error_m", p.max_position_error_m),
        ] {
            positive(key, &[v])?;
        }
        non_negative("controller.position.attitude_lag_s", &[p.attitude_lag_s])?;
        non_negative(
            "controller.position.thrust_direction_tau_s",
            &[p.thrust_direction_tau_s],
        )?;
        non_negative(
            "controller.position.yaw_stiffness_nm_per_rad",
            &[p.yaw_stiffness_nm_per_rad],
        )?;
        non_negative("controller.position.max_disturbance_mps2", &[p.max_disturbance_mps2])?;
        ensure(
            (0.0..=1.0).contains(&p.velocity_feedforward),
            "controller.position.velocity_feedforward",
            p.velocity_feedforward,
            "must be in [0, 1]",
        )?;
        ensure(
            p.max_tilt_deg < 60.0,
            "controller.position.max_tilt_deg",
            p.max_tilt_deg,
            "must be < 60",
        )?;
        let m = &self.modes;
        for (key, v) in [
            ("controller.modes.standoff_m", m.standoff_m),
            ("controller.modes.approach_speed_mps", m.approach_speed_mps),
            ("controller.modes.touchdown_speed_mps", m.touchdown_speed_mps),
            ("controller.modes.approach_overtravel_m", m.approach_overtravel_m),
            ("controller.modes.retreat_speed_mps", m.retreat_speed_mps),
            ("controller.modes.blind_retreat_m", m.blind_retreat_m),
            ("controller.modes.contact_threshold_n", m.contact_threshold_n),
            ("controller.modes.max_detach_s", m.max_detach_s),
            ("controller.modes.force_limit_n", m.force_limit_n),
            ("controller.modes.aligned_rot_tol_rad", m.aligned_rot_tol_rad),
            ("controller.modes.aligned_trans_tol_m", m.aligned_trans_tol_m),
            ("controller.modes.feature_timeout_s", m.feature_timeout_s),
            ("controller.modes.input_timeout_s", m.input_timeout_s),
        ] {
            positive(key, &[v])?;
        }
        non_negative("controller.modes.contact_debounce_s", &[m.contact_debounce_s])?;
        non_negative("controller.modes.touchdown_zone_m", &[m.touchdown_zone_m])?;
        non_negative("controller.modes.touchdown_blend_s", &[m.touchdown_blend_s])?;
        non_negative("controller.modes.release_threshold_n", &[m.release_threshold_n])?;
        non_negative("controller.modes.aligned_dwell_s", &[m.aligned_dwell_s])?;
        ensure(
            m.standoff_m > self.arm.l_cee(),
            "controller.modes.standoff_m",
            m.standoff_m,
            "must exceed l_cee (the contact depth of the camera)",
        )?;
        ensure(
            m.release_threshold_n < m.contact_threshold_n,
            "controller.modes.release_threshold_n",
            m.release_threshold_n,
            "must be below controller.modes.contact_threshold_n (hysteresis)",
        )?;
        ensure(
            m.touchdown_speed_mps <= m.approach_speed_mps,
            "controller.modes.touchdown_speed_mps",
            m.touchdown_speed_mps,
            "must not exceed controller.modes.approach_speed_mps (the guarded approach slows down)",
        )?;
        symmetric_range("controller.joints.roll_deg", self.joints.roll_deg)?;
        symmetric_range("controller.joints.pitch_deg", self.joints.pitch_deg)?;
        self.vision.validate("controller.vision")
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
        assert_eq!(err.key, "controller.gains.m_d");
        let c: ControllerConfig = toml::from_str("[modes]\nstandoff_m = 0.2").expect("parses");
        assert_eq!(
            c.validate().expect_err("inside l_cee").key,
            "controller.modes.standoff_m"
        );
        let c: ControllerConfig = toml::from_str("[modes]\ntouchdown_speed_mps = 0.08").expect("parses");
        assert_eq!(
            c.validate().expect_err("faster than the approach").key,
            "controller.modes.touchdown_speed_mps"
        );
    }
}
