//! Hover: hold the position the vehicle is at, nothing servoed. The loop starts here and
//! every task ends here.

use super::{Decision, ModeInputs, ModeMachine, Rejection};
use crate::control::{ControlLoop, LoopInput, Setpoints};
use aerotouch_proto::{Mode, ModeCommand as C, TransitionReason as R};

/// `Align` with fresh features starts a task (without them it is refused); nothing else
/// leaves hover.
pub(in crate::control) fn next(m: &ModeMachine, input: &ModeInputs) -> Decision {
    match input.command {
        Some(C::Align) if input.features_fresh => (Some((Mode::Align, R::Commanded)), None),
        Some(C::Align) => (None, Some(Rejection::NoFeatures)),
        Some(C::Approach) => (None, Some(Rejection::NotAligned)),
        Some(c @ C::Retreat) => (None, Some(m.not_applicable(c))),
        Some(C::Hold) | None => (None, None),
    }
}

impl ControlLoop {
    /// Entry: hold where the vehicle is; no filter, no retreat path.
    pub(in crate::control) fn enter_hover(&mut self, input: &LoopInput, sp: &mut Setpoints) {
        sp.p_d = input.state.position_m;
        self.filter = None;
        self.retreat = None;
    }
}
