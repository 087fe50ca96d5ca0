//! The control tick allocates nothing (docs/design.md: no allocation per tick), checked with a
//! counting global allocator while the loop runs through hover, align, approach and track.
#![allow(unsafe_code)] // a GlobalAlloc impl is unsafe by definition; it only counts.

use aerotouch_control::{ControlLoop, ControllerConfig, LoopInput, PointObservation, VehicleState};
use aerotouch_proto::{Jet, Mode, ModeCommand};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    // Per thread: the test harness allocates on its own threads meanwhile.
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|n| n.set(n.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_control_tick_does_not_allocate() {
    let cfg = ControllerConfig::default();
    let mut agent = ControlLoop::new(cfg).expect("valid");
    // A square-on view of the 0.14 m marker square at the stand-off depth.
    let depth = cfg.modes.standoff_m;
    let h = 0.07;
    let pixels =
        [(-h, h), (-h, -h), (h, -h), (h, h)].map(|(x, y)| cfg.camera.project(&Vector2::new(x / depth, y / depth)));
    let state = VehicleState {
        position_m: Vector3::new(0.0, 0.0, 1.5),
        velocity_mps: Vector3::zeros(),
        world_from_body: UnitQuaternion::identity(),
        body_rate_radps: Vector3::zeros(),
    };
    let dt = 0.005;
    let mut seen = Vec::with_capacity(8);
    let before = ALLOCATIONS.with(Cell::get);
    for k in 0..4000u32 {
        let t = f64::from(k) * dt;
        let input = LoopInput {
            time_s: t,
            state,
            joint_angles_rad: Vector2::zeros(),
            // Touch the surface after 5 s (the approach starts after ~2 s).
            force_n: if t > 5.0 { 1.0 } else { 0.0 },
            force_sample_s: t,
            frame: (k % 10 == 0).then_some(PointObservation {
                capture_time_s: t,
                points_px: Some(pixels),
            }),
            command: (k == 10).then_some(ModeCommand::Align),
            yaw_rate_cmd_radps: 0.0,
            force_ref: Jet::constant(2.0),
        };
        let out = agent.update(&input, dt);
        let mode = out.telemetry.mode;
        if seen.last() != Some(&mode) && seen.len() < seen.capacity() {
            seen.push(mode);
        }
    }
    let during = ALLOCATIONS.with(Cell::get) - before;
    assert!(
        seen.starts_with(&[Mode::Hover, Mode::Align, Mode::Approach, Mode::Track]),
        "{seen:?}"
    );
    assert_eq!(during, 0, "{during} allocations in 4000 ticks");
}
