//! The flight-controller protocol: what the agent says to PX4 over MAVLink 2 and what it
//! reads back, as pure functions (the UDP link is the agent's edge).
//!
//! PX4 works in NED (world) and FRD (body); aerotouch in ENU and FLU. Every message is
//! converted here and nowhere else:
//! R_ned_frd = R_ned_enu · R_enu_flu · R_flu_frd, with R_ned_enu swapping x and y and
//! negating z, and R_flu_frd = diag(1, −1, −1). A positive FLU pitch (nose down) is a
//! negative FRD pitch.

use aerotouch_model::state::AttitudeSetpoint;
use mavlink::dialects::common::{
    AttitudeTargetTypemask, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavState, MavType, ATTITUDE_DATA,
    COMMAND_LONG_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, SET_ATTITUDE_TARGET_DATA,
};
use mavlink::MavHeader;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

pub mod signing;

pub use signing::{FrameRefusal, Framing, Refused, SigningKey};

/// Who talks to whom.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FcIds {
    /// Our system and component (an onboard computer: component 191).
    pub system: u8,
    pub component: u8,
    /// The flight controller's system and component (PX4: 1, 1).
    pub target_system: u8,
    pub target_component: u8,
}

impl Default for FcIds {
    fn default() -> Self {
        FcIds {
            system: 1,
            component: 191,
            target_system: 1,
            target_component: 1,
        }
    }
}

/// PX4's main mode number for offboard control (in HEARTBEAT's `custom_mode`, bits 16–23).
pub const PX4_MAIN_MODE_OFFBOARD: u32 = 6;

/// R_ned_enu (= R_enu_ned: a reflection that is its own inverse).
fn ned_from_enu() -> Matrix3<f64> {
    Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0)
}

/// R_flu_frd (= R_frd_flu).
fn flu_from_frd() -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))
}

/// An ENU/FLU attitude as PX4's NED/FRD one.
pub fn ned_frd_from_enu_flu(world_from_body: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let r = ned_from_enu() * world_from_body.to_rotation_matrix().matrix() * flu_from_frd();
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r))
}

/// A NED/FRD attitude as ENU/FLU: the same map (both frame changes are their own
/// inverses).
pub fn enu_flu_from_ned_frd(world_from_body: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    ned_frd_from_enu_flu(world_from_body)
}

/// ENU ↔ NED for vectors (its own inverse).
pub fn swap_enu_ned(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.y, v.x, -v.z)
}

/// FLU ↔ FRD for body vectors (its own inverse).
pub fn swap_flu_frd(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.x, -v.y, -v.z)
}

/// SET_ATTITUDE_TARGET for a setpoint: attitude and normalized thrust, body rates
/// ignored. `None` when the setpoint is not finite or the thrust is outside [0, 1]
/// (never sent: the caller holds the last good one).
pub fn attitude_target(sp: &AttitudeSetpoint, time_boot_ms: u32, ids: &FcIds) -> Option<MavMessage> {
    let q = ned_frd_from_enu_flu(&sp.world_from_body);
    let c = q.as_ref().coords; // (i, j, k, w)
    let finite = c.iter().all(|v| v.is_finite()) && sp.thrust.is_finite();
    if !finite || !(0.0..=1.0).contains(&sp.thrust) {
        return None;
    }
    Some(MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
        time_boot_ms,
        q: [c.w as f32, c.x as f32, c.y as f32, c.z as f32],
        body_roll_rate: 0.0,
        body_pitch_rate: 0.0,
        body_yaw_rate: 0.0,
        thrust: sp.thrust as f32,
        target_system: ids.target_system,
        target_component: ids.target_component,
        type_mask: AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE,
    }))
}

/// The companion computer's HEARTBEAT (1 Hz).
pub fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn command(ids: &FcIds, command: MavCmd, params: [f32; 7]) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command,
        target_system: ids.target_system,
        target_component: ids.target_component,
        confirmation: 0,
    })
}

/// COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM.
pub fn arm(ids: &FcIds, arm: bool) -> MavMessage {
    let p1 = if arm { 1.0 } else { 0.0 };
    command(
        ids,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [p1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// COMMAND_LONG MAV_CMD_DO_SET_MODE to PX4's offboard mode.
pub fn offboard(ids: &FcIds) -> MavMessage {
    let custom = f32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits());
    command(
        ids,
        MavCmd::MAV_CMD_DO_SET_MODE,
        [custom, PX4_MAIN_MODE_OFFBOARD as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// What a flight-controller message tells the agent, in its frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FcReading {
    Heartbeat {
        armed: bool,
        offboard: bool,
    },
    Attitude {
        time_boot_ms: u32,
        /// ENU from FLU.
        world_from_body: UnitQuaternion<f64>,
        /// FLU, rad/s.
        body_rate_radps: Vector3<f64>,
    },
    LocalPosition {
        time_boot_ms: u32,
        /// ENU, m and m/s.
        position_m: Vector3<f64>,
        velocity_mps: Vector3<f64>,
    },
    /// A message the agent does not use.
    Other,
    /// A message with a non-finite value: counted, never applied.
    Invalid,
}

/// Converts a message from the flight controller.
pub fn read(msg: &MavMessage) -> FcReading {
    let finite = |vs: &[f32]| vs.iter().all(|v| v.is_finite());
    match msg {
        MavMessage::HEARTBEAT(h) if h.mavtype != MavType::MAV_TYPE_ONBOARD_CONTROLLER => FcReading::Heartbeat {
            armed: h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            offboard: h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                && (h.custom_mode >> 16) & 0xff == PX4_MAIN_MODE_OFFBOARD,
        },
        MavMessage::ATTITUDE(a) => {
            if !finite(&[a.roll, a.pitch, a.yaw, a.rollspeed, a.pitchspeed, a.yawspeed]) {
                return FcReading::Invalid;
            }
            let ned_frd = UnitQuaternion::from_euler_angles(f64::from(a.roll), f64::from(a.pitch), f64::from(a.yaw));
            FcReading::Attitude {
                time_boot_ms: a.time_boot_ms,
                world_from_body: enu_flu_from_ned_frd(&ned_frd),
                body_rate_radps: swap_flu_frd(&Vector3::new(
                    f64::from(a.rollspeed),
                    f64::from(a.pitchspeed),
                    f64::from(a.yawspeed),
                )),
            }
        }
        MavMessage::LOCAL_POSITION_NED(p) => {
            if !finite(&[p.x, p.y, p.z, p.vx, p.vy, p.vz]) {
                return FcReading::Invalid;
            }
            let v = |x: f32, y: f32, z: f32| swap_enu_ned(&Vector3::new(f64::from(x), f64::from(y), f64::from(z)));
            FcReading::LocalPosition {
                time_boot_ms: p.time_boot_ms,
                position_m: v(p.x, p.y, p.z),
                velocity_mps: v(p.vx, p.vy, p.vz),
            }
        }
        _ => FcReading::Other,
    }
}

/// ATTITUDE as a flight controller sends it, for an ENU/FLU state (the simulator's side).
pub fn attitude_report(
    time_boot_ms: u32,
    world_from_body: &UnitQuaternion<f64>,
    body_rate_radps: &Vector3<f64>,
) -> MavMessage {
    let (roll, pitch, yaw) = ned_frd_from_enu_flu(world_from_body).euler_angles();
    let w = swap_flu_frd(body_rate_radps);
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms,
        roll: roll as f32,
        pitch: pitch as f32,
        yaw: yaw as f32,
        rollspeed: w.x as f32,
        pitchspeed: w.y as f32,
        yawspeed: w.z as f32,
    })
}

/// LOCAL_POSITION_NED for an ENU position and velocity (the simulator's side).
pub fn local_position_report(time_boot_ms: u32, position_m: &Vector3<f64>, velocity_mps: &Vector3<f64>) -> MavMessage {
    let (p, v) = (swap_enu_ned(position_m), swap_enu_ned(velocity_mps));
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms,
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        vx: v.x as f32,
        vy: v.y as f32,
        vz: v.z as f32,
    })
}

/// What a flight controller makes of a companion computer's message (the simulator's
/// side of the link; PX4 does the same).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FcRequest {
    /// SET_ATTITUDE_TARGET, in our frames; `None` fields were not finite or out of range.
    Setpoint(Option<AttitudeSetpoint>),
    Arm(bool),
    Offboard,
    /// A COMMAND_LONG the flight controller does not support (answered as unsupported).
    UnsupportedCommand(MavCmd),
    /// The companion's HEARTBEAT.
    Heartbeat,
    Other,
}

/// Reads a message addressed to the flight controller `ids.target_*`; `None` when it is
/// addressed to someone else.
pub fn request(msg: &MavMessage, ids: &FcIds) -> Option<FcRequest> {
    let for_us = |sys: u8, comp: u8| sys == ids.target_system && (comp == ids.target_component || comp == 0);
    Some(match msg {
        MavMessage::SET_ATTITUDE_TARGET(d) => {
            if !for_us(d.target_system, d.target_component) {
                return None;
            }
            let [w, x, y, z] = d.q.map(f64::from);
            let thrust = f64::from(d.thrust);
            let ok = [w, x, y, z, thrust].iter().all(|v| v.is_finite())
                && (0.0..=1.0).contains(&thrust)
                && ((w * w + x * x + y * y + z * z).sqrt() - 1.0).abs() < 1e-3;
            FcRequest::Setpoint(ok.then(|| {
                let ned_frd = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
                AttitudeSetpoint {
                    world_from_body: enu_flu_from_ned_frd(&ned_frd),
                    thrust,
                }
            }))
        }
        MavMessage::COMMAND_LONG(c) => {
            if !for_us(c.target_system, c.target_component) {
                return None;
            }
            match c.command {
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => FcRequest::Arm(c.param1 > 0.5),
                MavCmd::MAV_CMD_DO_SET_MODE if c.param2 as u32 == PX4_MAIN_MODE_OFFBOARD => FcRequest::Offboard,
                other => FcRequest::UnsupportedCommand(other),
            }
        }
        MavMessage::HEARTBEAT(h) if h.mavtype == MavType::MAV_TYPE_ONBOARD_CONTROLLER => FcRequest::Heartbeat,
        _ => FcRequest::Other,
    })
}

/// A PX4 quadrotor's HEARTBEAT (the simulator's side): armed flag, PX4's main mode in
/// bits 16–23 of the custom mode (offboard = 6).
pub fn autopilot_heartbeat(armed: bool, offboard: bool) -> MavMessage {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: if offboard {
            PX4_MAIN_MODE_OFFBOARD << 16
        } else {
            3 << 16
        },
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode,
        system_status: if armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        },
        mavlink_version: 3,
    })
}

/// COMMAND_ACK for a command (accepted or not).
pub fn command_ack(command: MavCmd, accepted: bool) -> MavMessage {
    MavMessage::COMMAND_ACK(mavlink::dialects::common::COMMAND_ACK_DATA {
        command,
        result: if accepted {
            mavlink::dialects::common::MavResult::MAV_RESULT_ACCEPTED
        } else {
            mavlink::dialects::common::MavResult::MAV_RESULT_UNSUPPORTED
        },
    })
}

/// One MAVLink 2 frame.
pub fn encode(ids: &FcIds, sequence: u8, msg: &MavMessage) -> Vec<u8> {
    let header = MavHeader {
        system_id: u32::from(ids.system),
        component_id: ids.component,
        sequence,
    };
    let mut out = Vec::with_capacity(280);
    // Writing to a Vec cannot fail.
    let _ = mavlink::write_v2_msg(&mut out, header, msg);
    out
}

/// Reads one MAVLink 2 frame (CRC checked).
pub fn decode(bytes: &[u8]) -> Result<(MavHeader, MavMessage), String> {
    let mut reader = mavlink::MavlinkReader::new(bytes);
    reader
        .read_any_message::<MavMessage>()
        .map_err(|e| format!("not a MAVLink 2 common-dialect frame: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setpoint(roll: f64, pitch: f64, yaw: f64, thrust: f64) -> AttitudeSetpoint {
        AttitudeSetpoint {
            world_from_body: UnitQuaternion::from_euler_angles(roll, pitch, yaw),
            thrust,
        }
    }

    #[test]
    fn frames_convert_as_px4_expects() {
        // Level, nose east (ENU yaw 0): NED yaw +90°, no roll or pitch.
        let (r, p, y) = ned_frd_from_enu_flu(&UnitQuaternion::identity()).euler_angles();
        assert!(r.abs() < 1e-12 && p.abs() < 1e-12 && (y - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // Nose north (ENU yaw +90°): NED yaw 0.
        let north = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let (_, _, y) = ned_frd_from_enu_flu(&north).euler_angles();
        assert!(y.abs() < 1e-12);
        // FLU pitch +0.1 (nose down) is FRD pitch −0.1; FLU roll +0.1 (left side up,
        // right wing down) is FRD roll +0.1.
        let (r, p, _) = ned_frd_from_enu_flu(&UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3)).euler_angles();
        assert!((r - 0.1).abs() < 1e-12 && (p + 0.2).abs() < 1e-12, "{r} {p}");
        // Both ways are inverses; the body's forward axis is the same physical direction.
        for k in 0..50 {
            let f = f64::from(k);
            let q = UnitQuaternion::from_euler_angles(0.37 * f.sin(), 0.21 * f.cos(), 0.9 * f);
            let there = ned_frd_from_enu_flu(&q);
            assert!(enu_flu_from_ned_frd(&there).angle_to(&q) < 1e-12);
            let fwd_enu = q * Vector3::x();
            let fwd_ned = there * Vector3::x();
            assert!((swap_enu_ned(&fwd_enu) - fwd_ned).norm() < 1e-12);
            let up_flu = q * Vector3::z();
            let down_frd = there * Vector3::z();
            assert!((swap_enu_ned(&up_flu) + down_frd).norm() < 1e-12);
        }
    }

    #[test]
    fn attitude_target_round_trips_through_a_frame() {
        let ids = FcIds::default();
        let sp = setpoint(0.05, -0.1, 0.4, 0.47);
        let msg = attitude_target(&sp, 1234, &ids).expect("finite");
        let bytes = encode(&ids, 9, &msg);
        assert_eq!(bytes[0], 0xFD, "MAVLink 2");
        let (header, back) = decode(&bytes).expect("decodes");
        assert_eq!((header.system_id, header.component_id, header.sequence), (1, 191, 9));
        let MavMessage::SET_ATTITUDE_TARGET(d) = back else {
            panic!("{back:?}")
        };
        assert_eq!((d.target_system, d.target_component, d.time_boot_ms), (1, 1, 1234));
        assert!((f64::from(d.thrust) - 0.47).abs() < 1e-6);
        let norm = d.q.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>().sqrt();
        assert!((norm - 1.0).abs() < 1e-6);
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f64::from(d.q[0]),
            f64::from(d.q[1]),
            f64::from(d.q[2]),
            f64::from(d.q[3]),
        ));
        assert!(enu_flu_from_ned_frd(&q).angle_to(&sp.world_from_body) < 1e-6);
        assert!(d
            .type_mask
            .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE));
        assert!(!d
            .type_mask
            .contains(AttitudeTargetTypemask::ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE));
        // Not finite or out of range: nothing to send.
        assert!(attitude_target(&setpoint(0.0, 0.0, 0.0, f64::NAN), 0, &ids).is_none());
        assert!(attitude_target(&setpoint(0.0, 0.0, 0.0, 1.2), 0, &ids).is_none());
    }

    #[test]
    fn reports_read_back_in_our_frames() {
        let q = UnitQuaternion::from_euler_angles(0.02, -0.08, 1.1);
        let w = Vector3::new(0.1, -0.2, 0.3);
        match read(&attitude_report(5, &q, &w)) {
            FcReading::Attitude {
                world_from_body,
                body_rate_radps,
                time_boot_ms,
            } => {
                assert_eq!(time_boot_ms, 5);
                assert!(world_from_body.angle_to(&q) < 1e-6);
                assert!((body_rate_radps - w).norm() < 1e-6);
            }
            other => panic!("{other:?}"),
        }
        let (p, v) = (Vector3::new(0.3, -1.0, 1.5), Vector3::new(0.01, 0.02, -0.03));
        match read(&local_position_report(6, &p, &v)) {
            FcReading::LocalPosition {
                position_m,
                velocity_mps,
                ..
            } => assert!((position_m - p).norm() < 1e-6 && (velocity_mps - v).norm() < 1e-6),
            other => panic!("{other:?}"),
        }
        let mut bad = attitude_report(5, &q, &w);
        if let MavMessage::ATTITUDE(a) = &mut bad {
            a.pitch = f32::NAN;
        }
        assert_eq!(read(&bad), FcReading::Invalid);
        // A PX4 heartbeat: armed, custom mode offboard.
        let px4 = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: PX4_MAIN_MODE_OFFBOARD << 16,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        });
        assert_eq!(
            read(&px4),
            FcReading::Heartbeat {
                armed: true,
                offboard: true
            }
        );
        // Our own heartbeat (echoed on a shared link) is not the flight controller's.
        assert_eq!(read(&heartbeat()), FcReading::Other);
    }

    #[test]
    fn the_flight_controller_side_reads_what_we_send() {
        let ids = FcIds::default();
        let sp = setpoint(0.05, -0.1, 0.4, 0.47);
        let msg = attitude_target(&sp, 5, &ids).expect("finite");
        let Some(FcRequest::Setpoint(Some(back))) = request(&msg, &ids) else {
            panic!("not read")
        };
        assert!(back.world_from_body.angle_to(&sp.world_from_body) < 1e-6);
        assert!((back.thrust - 0.47).abs() < 1e-6);
        assert_eq!(request(&arm(&ids, true), &ids), Some(FcRequest::Arm(true)));
        assert_eq!(request(&offboard(&ids), &ids), Some(FcRequest::Offboard));
        assert_eq!(request(&heartbeat(), &ids), Some(FcRequest::Heartbeat));
        // Someone else's setpoint is not ours.
        let other = FcIds {
            target_system: 7,
            ..ids
        };
        assert_eq!(request(&attitude_target(&sp, 5, &other).expect("finite"), &ids), None);
        // Our heartbeat as PX4 sends it reads back as armed and offboard.
        assert_eq!(
            read(&autopilot_heartbeat(true, true)),
            FcReading::Heartbeat {
                armed: true,
                offboard: true
            }
        );
        assert_eq!(
            read(&autopilot_heartbeat(false, false)),
            FcReading::Heartbeat {
                armed: false,
                offboard: false
            }
        );
    }

    #[test]
    fn commands_and_garbage() {
        let ids = FcIds::default();
        let MavMessage::COMMAND_LONG(c) = offboard(&ids) else {
            panic!("command")
        };
        assert_eq!((c.command, c.param1, c.param2), (MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0));
        let MavMessage::COMMAND_LONG(c) = arm(&ids, true) else {
            panic!("command")
        };
        assert_eq!((c.command, c.param1), (MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0));
        assert!(decode(b"hello").is_err());
        let mut bytes = encode(&ids, 0, &heartbeat());
        let last = bytes.len() - 1;
        bytes[last] ^= 0xff; // CRC
        assert!(decode(&bytes).is_err());
    }
}
