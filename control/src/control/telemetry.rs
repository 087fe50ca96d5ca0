//! The tick's record: one `ControlTelemetry` (proto's), assembled here from what the tick
//! computed, and carried whole to every edge (the agent's state, the lockstep trace, the
//! ground, Rerun). A new signal is a field of the record and its line here.

use super::{ControlLoop, LoopInput, Servo, Setpoints, Tick};
use crate::modes::ModeStep;
use crate::position::PositionOutput;
use aerotouch_proto::message::ControlTelemetry;
use aerotouch_proto::Jet;
use nalgebra::{Vector2, Vector3};

/// What one tick with a usable state computed, for its record.
pub(super) struct Done<'a> {
    pub input: &'a LoopInput,
    pub tick: &'a Tick,
    pub step: &'a ModeStep,
    /// The reference flown (track only).
    pub jet: Option<Jet>,
    pub servo: &'a Servo,
    pub sp: &'a Setpoints,
    pub v_world: Vector3<f64>,
    pub pos: &'a PositionOutput,
    pub joint_target: Vector2<f64>,
    pub sensor_fault: bool,
}

impl ControlLoop {
    /// The record of a tick with a usable state.
    pub(super) fn record(&self, d: &Done) -> ControlTelemetry {
        let (tick, servo) = (d.tick, d.servo);
        ControlTelemetry {
            time_s: d.input.time_s,
            mode: d.step.mode,
            t0_s: self.t0_s,
            force_n: d.input.force_n,
            force_rate_nps: tick.force_rate,
            f_d_n: d.jet.map_or(0.0, |j| j.value()),
            f_d_rate_nps: d.jet.map_or(0.0, |j| j.rate()),
            z_f: servo.z_f,
            s_z: tick.features.map(|fs| fs.s_t(self.c_scale).z),
            s_z_d: self.s_t_des.z,
            s_z_d_rate: servo.s_z_d_rate,
            e_s_t: servo.ibvs.map(|o| o.e_s_t.into()),
            e_s_r: servo.ibvs.map(|o| o.e_s_r.into()),
            features_fresh: tick.fresh,
            in_contact: d.step.in_contact,
            detached: d.step.detached,
            blind_retreat: self.retreat.is_some_and(|r| r.blind),
            ibvs_singular: servo.ibvs.is_some_and(|o| o.singular),
            camera_twist: servo.ibvs.map(|o| {
                let (v, w) = (o.linear_mps, o.angular_radps);
                [v.x, v.y, v.z, w.x, w.y, w.z]
            }),
            tool_pitch_rad: tick.euler.y + tick.theta.y,
            p_d_m: d.sp.p_d.into(),
            v_d_mps: d.v_world.into(),
            yaw_d_rad: d.sp.yaw_d,
            accel_cmd_mps2: d.pos.accel_cmd_mps2.into(),
            disturbance_mps2: d.pos.disturbance_mps2.into(),
            thrust: d.pos.setpoint.thrust,
            joint_target_rad: d.joint_target.into(),
            c_scale: self.c_scale,
            sensor_fault: d.sensor_fault,
            frames_invalid: self.frames_invalid,
            commands_rejected: self.commands_rejected,
            inputs_rejected: self.guard.rejected,
        }
    }

    /// The record of a tick without a usable state: the mode, the hover thrust sent, the
    /// counters; every other signal at rest.
    pub(super) fn record_without_state(&self, time_s: f64, thrust: f64, sensor_fault: bool) -> ControlTelemetry {
        ControlTelemetry {
            thrust,
            c_scale: self.c_scale,
            sensor_fault,
            frames_invalid: self.frames_invalid,
            commands_rejected: self.commands_rejected,
            inputs_rejected: self.guard.rejected,
            ..ControlTelemetry::at_rest(time_s, self.mode())
        }
    }

    /// A held record (a short state dropout) with this tick's time and counters.
    pub(super) fn restamp(&self, record: &mut ControlTelemetry, time_s: f64) {
        record.time_s = time_s;
        record.frames_invalid = self.frames_invalid;
        record.commands_rejected = self.commands_rejected;
        record.inputs_rejected = self.guard.rejected;
    }
}
