//! The geometry the recording draws, as pure functions: where the arm, the tool tip and
//! the camera are on the body (the agent's kinematics, docs/control-law.md), where the desired
//! features put the four points in the image, and the surface patch the camera sees.
//!
//! Frames: world ENU, body FLU, tool = body rotated by `Rx(θ1)·Ry(θ2)` about the arm base,
//! camera x right / y down / z along the tool's x axis.

use nalgebra::{Matrix3, Vector2, Vector3};
use std::collections::BTreeMap;

/// The vehicle's geometry, as the agent reports it (its `controller.arm.*` and
/// `controller.camera.*` parameters).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geometry {
    /// Arm base (both joint axes) in the body frame, m.
    pub base_in_body_m: [f64; 3],
    /// Camera centre and tool tip in the tool frame, m.
    pub camera_in_tool_m: [f64; 3],
    pub tip_in_tool_m: [f64; 3],
    pub camera: Intrinsics,
}

/// A pinhole camera (distortion is not drawn).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
}

impl Intrinsics {
    pub fn normalize(&self, px: [f64; 2]) -> Vector2<f64> {
        Vector2::new((px[0] - self.cx_px) / self.fx_px, (px[1] - self.cy_px) / self.fy_px)
    }

    pub fn pixel(&self, n: &Vector2<f64>) -> [f64; 2] {
        [self.cx_px + self.fx_px * n.x, self.cy_px + self.fy_px * n.y]
    }
}

impl Geometry {
    /// From the agent's parameters (`ParamReply::values`); the error names what is missing
    /// or unusable.
    pub fn from_params(values: &BTreeMap<String, f64>) -> Result<Self, String> {
        let get = |name: &str| -> Result<f64, String> {
            let full = format!("controller.{name}");
            match values.get(&full) {
                Some(v) if v.is_finite() => Ok(*v),
                Some(v) => Err(format!("{full} = {v} is not finite")),
                None => Err(format!("the agent did not report {full}")),
            }
        };
        let vec3 = |name: &str| -> Result<[f64; 3], String> {
            Ok([
                get(&format!("{name}.0"))?,
                get(&format!("{name}.1"))?,
                get(&format!("{name}.2"))?,
            ])
        };
        let size = |name: &str| -> Result<u32, String> {
            let v = get(name)?;
            if (1.0..=65_535.0).contains(&v) && v.fract() == 0.0 {
                Ok(v as u32)
            } else {
                Err(format!("controller.{name} = {v} is not an image size"))
            }
        };
        let camera = Intrinsics {
            width_px: size("camera.width_px")?,
            height_px: size("camera.height_px")?,
            fx_px: get("camera.fx_px")?,
            fy_px: get("camera.fy_px")?,
            cx_px: get("camera.cx_px")?,
            cy_px: get("camera.cy_px")?,
        };
        if camera.fx_px <= 0.0 || camera.fy_px <= 0.0 {
            return Err("the camera's focal lengths must be positive".into());
        }
        Ok(Geometry {
            base_in_body_m: vec3("arm.base_in_body_m")?,
            camera_in_tool_m: vec3("arm.camera_in_tool_m")?,
            tip_in_tool_m: vec3("arm.tip_in_tool_m")?,
            camera,
        })
    }

    /// R_ba = Rx(θ1)·Ry(θ2).
    pub fn tool_in_body(&self, joints_rad: [f64; 2]) -> Matrix3<f64> {
        let (s1, c1) = joints_rad[0].sin_cos();
        let (s2, c2) = joints_rad[1].sin_cos();
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, c1, -s1, 0.0, s1, c1);
        let ry = Matrix3::new(c2, 0.0, s2, 0.0, 1.0, 0.0, -s2, 0.0, c2);
        rx * ry
    }

    /// The tool tip in the body frame.
    pub fn tip_in_body(&self, joints_rad: [f64; 2]) -> Vector3<f64> {
        Vector3::from(self.base_in_body_m) + self.tool_in_body(joints_rad) * Vector3::from(self.tip_in_tool_m)
    }

    /// (R_bc, p_bc): the camera's axes and centre in the body frame.
    pub fn camera_in_body(&self, joints_rad: [f64; 2]) -> (Matrix3<f64>, Vector3<f64>) {
        let r_ba = self.tool_in_body(joints_rad);
        let r_ac = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        (
            r_ba * r_ac,
            Vector3::from(self.base_in_body_m) + r_ba * Vector3::from(self.camera_in_tool_m),
        )
    }

    /// The direction the tool points (its x axis) in the body frame.
    pub fn tool_axis_in_body(&self, joints_rad: [f64; 2]) -> Vector3<f64> {
        self.tool_in_body(joints_rad) * Vector3::x()
    }
}

/// Where the desired features put the four points: the current quadrilateral moved so its
/// centroid is the desired one and scaled to the desired s_z (s_t = s_z·[x_g, y_g, 1], and
/// the points' spread goes as 1/s_z). `e_s_t = s_t,d − s_t` as the agent reports it. The
/// rotational error is not drawn: the shape stays the current one. `None` when the inputs
/// make no such picture (s_z or the desired s_z not positive).
pub fn desired_points_px(
    points_px: &[[f64; 2]; 4],
    s_z: f64,
    e_s_t: [f64; 3],
    camera: &Intrinsics,
) -> Option<[[f64; 2]; 4]> {
    let n: Vec<Vector2<f64>> = points_px.iter().map(|p| camera.normalize(*p)).collect();
    let g = n.iter().sum::<Vector2<f64>>() / 4.0;
    let s_t = Vector3::new(s_z * g.x, s_z * g.y, s_z);
    let s_t_d = s_t + Vector3::from(e_s_t);
    if !(s_z > 0.0 && s_t_d.z > 0.0 && s_t_d.iter().all(|v| v.is_finite())) {
        return None;
    }
    let g_d = Vector2::new(s_t_d.x / s_t_d.z, s_t_d.y / s_t_d.z);
    let scale = s_z / s_t_d.z;
    let mut out = [[0.0; 2]; 4];
    for (o, p) in out.iter_mut().zip(&n) {
        *o = camera.pixel(&(g_d + (p - g) * scale));
    }
    Some(out)
}

/// The surface patch the camera sees, in the camera frame: the four points back-projected
/// to depth `depth_m` (the plane taken parallel to the image, as eq. 12 does).
pub fn surface_in_camera(points_px: &[[f64; 2]; 4], depth_m: f64, camera: &Intrinsics) -> [[f64; 3]; 4] {
    points_px.map(|p| {
        let n = camera.normalize(p);
        [n.x * depth_m, n.y * depth_m, depth_m]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Intrinsics {
        Intrinsics {
            width_px: 752,
            height_px: 480,
            fx_px: 500.0,
            fy_px: 500.0,
            cx_px: 376.0,
            cy_px: 240.0,
        }
    }

    fn geometry() -> Geometry {
        Geometry {
            base_in_body_m: [0.12, 0.0, -0.08],
            camera_in_tool_m: [0.2, 0.0, 0.05],
            tip_in_tool_m: [0.5, 0.0, 0.0],
            camera: camera(),
        }
    }

    const SQUARE: [[f64; 2]; 4] = [[326.0, 290.0], [326.0, 190.0], [426.0, 190.0], [426.0, 290.0]];

    #[test]
    fn desired_points_are_the_current_ones_without_error() {
        let d = desired_points_px(&SQUARE, 0.4, [0.0; 3], &camera()).expect("defined");
        for (a, b) in d.iter().zip(&SQUARE) {
            assert!((a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn desired_points_follow_centroid_and_depth() {
        // Desired s_z half the current one: the quadrilateral doubles; the desired centroid
        // (s_t,d x / s_t,d z) is +0.1 in normalized x.
        let s_z = 0.4;
        let e = [0.1 * 0.2 - 0.0, 0.0, 0.2 - s_z];
        let d = desired_points_px(&SQUARE, s_z, e, &camera()).expect("defined");
        let width = d[2][0] - d[1][0];
        assert!((width - 200.0).abs() < 1e-9, "{width}");
        let cx = d.iter().map(|p| p[0]).sum::<f64>() / 4.0;
        assert!((cx - (376.0 + 500.0 * 0.1)).abs() < 1e-9, "{cx}");
        assert!(desired_points_px(&SQUARE, 0.4, [0.0, 0.0, -0.5], &camera()).is_none());
        assert!(desired_points_px(&SQUARE, 0.0, [0.0; 3], &camera()).is_none());
    }

    #[test]
    fn arm_at_zero_is_the_body_frame() {
        let g = geometry();
        let tip = g.tip_in_body([0.0, 0.0]);
        assert!((tip - Vector3::new(0.62, 0.0, -0.08)).norm() < 1e-12);
        let (r_bc, p_bc) = g.camera_in_body([0.0, 0.0]);
        // The optical axis (camera z) is the body's x; camera y (down) is −body z.
        assert!((r_bc * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((r_bc * Vector3::y() + Vector3::z()).norm() < 1e-12);
        assert!((p_bc - Vector3::new(0.32, 0.0, -0.03)).norm() < 1e-12);
    }

    #[test]
    fn pitching_the_arm_down_lowers_the_tip() {
        // Ry(+θ2) turns x toward −z: a positive pitch points the tool down (FLU).
        let g = geometry();
        let tip = g.tip_in_body([0.0, 0.3]);
        assert!(tip.z < -0.08 - 0.1, "{tip}");
        assert!((g.tool_axis_in_body([0.0, 0.3]).norm() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn surface_lies_at_the_depth_along_the_rays() {
        let s = surface_in_camera(&SQUARE, 0.3, &camera());
        for (p, px) in s.iter().zip(&SQUARE) {
            assert_eq!(p[2], 0.3);
            let back = camera().pixel(&Vector2::new(p[0] / p[2], p[1] / p[2]));
            assert!((back[0] - px[0]).abs() < 1e-9 && (back[1] - px[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn geometry_from_the_agents_parameters() {
        let g = geometry();
        let mut v = BTreeMap::new();
        for (name, xs) in [
            ("arm.base_in_body_m", g.base_in_body_m),
            ("arm.camera_in_tool_m", g.camera_in_tool_m),
            ("arm.tip_in_tool_m", g.tip_in_tool_m),
        ] {
            for (i, x) in xs.iter().enumerate() {
                v.insert(format!("controller.{name}.{i}"), *x);
            }
        }
        for (name, x) in [
            ("width_px", 752.0),
            ("height_px", 480.0),
            ("fx_px", 500.0),
            ("fy_px", 500.0),
            ("cx_px", 376.0),
            ("cy_px", 240.0),
        ] {
            v.insert(format!("controller.camera.{name}"), x);
        }
        assert_eq!(Geometry::from_params(&v), Ok(g));
        v.remove("controller.camera.cy_px");
        let e = Geometry::from_params(&v).expect_err("missing");
        assert!(e.contains("controller.camera.cy_px"), "{e}");
        v.insert("controller.camera.cy_px".into(), 240.0);
        v.insert("controller.camera.width_px".into(), 0.5);
        assert!(Geometry::from_params(&v).is_err());
    }
}
