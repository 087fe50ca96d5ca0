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
use aerotouch_proto::param::{self, Group, Spec};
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
    /// Units with s_z in metres, forces in newtons and m_d a pure weight (docs/control-law.md,
    /// eq. 11): k·e_f has the units of m_d·ṡ_d.
    pub const PARAMS: &'static [Spec] = &[
        Spec::positive("m_d", ""),
        Spec::positive("b_d", "1/s"),
        Spec::positive("k", "m/(N·s)"),
        Spec::positive("k1", "1/s"),
        Spec::positive("k_t1", "1/s"),
        Spec::positive("k_t2", "1/s"),
        Spec::positive("k_r1", "1/s"),
        Spec::positive("k_r2", "1/s"),
        Spec::positive("k_r3", "1/s"),
        Spec::positive("lambda1", "1/s"),
        Spec::non_negative("lambda2", "1/s"),
        Spec::non_negative("lambda3", "m/s³"),
        Spec::positive("epsilon", "N/s"),
    ];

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

impl FilterConfig {
    pub const PARAMS: &'static [Spec] = &[
        Spec::at_least("max_step_s", "s", 1e-4),
        Spec::positive("force_rate_tau_s", "s"),
        Spec::positive("max_lead_m", "m"),
    ];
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

impl IbvsConfig {
    pub const PARAMS: &'static [Spec] = &[
        Spec::positive("min_det_l_rr", ""),
        Spec::positive("max_linear_mps", "m/s").safety(),
        Spec::positive("max_angular_radps", "rad/s").safety(),
        Spec::positive("free_flight_k_t", "1/s"),
        Spec::positive("free_flight_k_r", "1/s"),
    ];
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

impl TargetConfig {
    pub const PARAMS: &'static [Spec] = &[
        Spec::positive("marker_diagonal_m", "m").fixed(),
        Spec::finite("s_r_desired", "").fixed(),
        Spec::finite("centroid_desired_m", "m").fixed(),
    ];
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

impl JointLimits {
    pub const PARAMS: &'static [Spec] = &[
        Spec::finite("roll_deg", "deg").fixed(),
        Spec::finite("pitch_deg", "deg").fixed(),
    ];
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
    /// The position controller's gains as this force path uses them: the moment channel and
    /// the velocity lead are our force path's, like the thrust-direction channel, and the
    /// paper's loop runs without them.
    pub fn position_gains(&self) -> PositionGains {
        match self.force_path {
            ForcePath::Feedforward => self.position,
            ForcePath::Paper => PositionGains {
                contact_velocity_lead_s: 0.0,
                attitude_stiffness_nm_per_rad: 0.0,
                ..self.position
            },
        }
    }

    /// The specs of every number, by the struct that holds it (docs/protocol.md,
    /// `param_reply`).
    pub const PARAM_GROUPS: &'static [Group] = &[
        ("gains", Gains::PARAMS),
        ("filter", FilterConfig::PARAMS),
        ("ibvs", IbvsConfig::PARAMS),
        ("target", TargetConfig::PARAMS),
        ("camera", CameraIntrinsics::PARAMS),
        ("arm", ArmGeometry::PARAMS),
        ("joints", JointLimits::PARAMS),
        ("position", PositionGains::PARAMS),
        ("modes", ModesConfig::PARAMS),
        ("vision", aerotouch_model::vision::VisionConfig::PARAMS),
    ];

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

    /// Checks every value the loop divides by, integrates with, or relies on: each number
    /// in its spec's range, then the rules between them.
    pub fn validate(&self) -> Result<(), ConfigError> {
        use aerotouch_proto::validate::{ensure, positive, symmetric_range};
        let prefix = "controller";
        param::check(prefix, self, Self::PARAM_GROUPS)?;
        let key = |k: &str| format!("{prefix}.{k}");
        positive(&key("arm l_cee (tip x − camera x)"), &[self.arm.l_cee()])?;
        let m = &self.modes;
        ensure(
            m.standoff_m > self.arm.l_cee(),
            &key("modes.standoff_m"),
            m.standoff_m,
            "must exceed l_cee (the contact depth of the camera)",
        )?;
        ensure(
            m.release_threshold_n < m.contact_threshold_n,
            &key("modes.release_threshold_n"),
            m.release_threshold_n,
            "must be below controller.modes.contact_threshold_n (hysteresis)",
        )?;
        ensure(
            m.touchdown_speed_mps <= m.approach_speed_mps,
            &key("modes.touchdown_speed_mps"),
            m.touchdown_speed_mps,
            "must not exceed controller.modes.approach_speed_mps (the guarded approach slows down)",
        )?;
        symmetric_range(&key("joints.roll_deg"), self.joints.roll_deg)?;
        symmetric_range(&key("joints.pitch_deg"), self.joints.pitch_deg)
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
