//! Pinhole camera intrinsics with Brown–Conrady distortion (k1, k2, p1, p2), the model
//! OpenCV calibrates.
//!
//! Camera frame: x right, y down, z along the optical axis. Normalized image coordinates
//! are x = X/Z, y = Y/Z; pixels are u = fx·x_d + cx, v = fy·y_d + cy where (x_d, y_d) is
//! the distorted normalized point.

use aerotouch_proto::param::Spec;
use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraIntrinsics {
    /// Image size in pixels.
    pub width_px: u32,
    pub height_px: u32,
    /// Focal lengths in pixels.
    pub fx_px: f64,
    pub fy_px: f64,
    /// Principal point in pixels.
    pub cx_px: f64,
    pub cy_px: f64,
    /// Radial distortion.
    pub k1: f64,
    pub k2: f64,
    /// Tangential distortion.
    pub p1: f64,
    pub p2: f64,
}

impl Default for CameraIntrinsics {
    /// mvBlueFOX-MLC200wG class (MT9V034, 752×480, 6 µm pixels) behind a ~2.8 mm lens:
    /// fx = fy ≈ 460 px and a mild barrel distortion, as docs/control-law.md estimates.
    fn default() -> Self {
        CameraIntrinsics {
            width_px: 752,
            height_px: 480,
            fx_px: 460.0,
            fy_px: 460.0,
            cx_px: 376.0,
            cy_px: 240.0,
            k1: -0.05,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
        }
    }
}

impl CameraIntrinsics {
    /// Distortion coefficients below 1 in magnitude: beyond that the model folds over
    /// inside the image.
    pub const PARAMS: &'static [Spec] = &[
        Spec::at_least("width_px", "px", 1.0).fixed(),
        Spec::at_least("height_px", "px", 1.0).fixed(),
        Spec::positive("fx_px", "px").fixed(),
        Spec::positive("fy_px", "px").fixed(),
        Spec::finite("cx_px", "px").fixed(),
        Spec::finite("cy_px", "px").fixed(),
        Spec::within("k1", "", -1.0, 1.0).open_below().open_above().fixed(),
        Spec::within("k2", "", -1.0, 1.0).open_below().open_above().fixed(),
        Spec::within("p1", "", -1.0, 1.0).open_below().open_above().fixed(),
        Spec::within("p2", "", -1.0, 1.0).open_below().open_above().fixed(),
    ];

    /// Applies the lens distortion to a normalized point.
    pub fn distort(&self, p: &Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (p.x, p.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Inverts [`Self::distort`] by fixed-point iteration (converges for the mild
    /// distortion of machine-vision lenses; 20 iterations reach ~1e-12 at the corners).
    pub fn undistort(&self, pd: &Vector2<f64>) -> Vector2<f64> {
        let mut p = *pd;
        for _ in 0..20 {
            let (x, y) = (p.x, p.y);
            let r2 = x * x + y * y;
            let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
            let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
            let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
            p = Vector2::new((pd.x - dx) / radial, (pd.y - dy) / radial);
        }
        p
    }

    /// Normalized (undistorted) point → pixel.
    pub fn project(&self, p: &Vector2<f64>) -> Vector2<f64> {
        let d = self.distort(p);
        Vector2::new(self.fx_px * d.x + self.cx_px, self.fy_px * d.y + self.cy_px)
    }

    /// Pixel → normalized (undistorted) point.
    pub fn normalize(&self, px: &Vector2<f64>) -> Vector2<f64> {
        let d = Vector2::new((px.x - self.cx_px) / self.fx_px, (px.y - self.cy_px) / self.fy_px);
        self.undistort(&d)
    }

    /// Whether a pixel lies inside the image with `margin_px` to spare on every side.
    pub fn contains(&self, px: &Vector2<f64>, margin_px: f64) -> bool {
        px.x >= margin_px
            && px.y >= margin_px
            && px.x <= f64::from(self.width_px) - 1.0 - margin_px
            && px.y <= f64::from(self.height_px) - 1.0 - margin_px
    }

    /// Every value in its spec's range; `prefix` names the table in errors
    /// (`world.camera.intrinsics.fx_px`).
    pub fn validate(&self, prefix: &str) -> Result<(), aerotouch_proto::validate::Invalid> {
        aerotouch_proto::param::check(prefix, self, &[("", Self::PARAMS)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn undistort_inverts_distort_across_the_image() {
        let cam = CameraIntrinsics {
            k1: -0.12,
            k2: 0.03,
            p1: 0.001,
            p2: -0.0015,
            ..CameraIntrinsics::default()
        };
        for i in 0..=20 {
            for j in 0..=20 {
                let px = Vector2::new(752.0 * f64::from(i) / 20.0, 480.0 * f64::from(j) / 20.0);
                let n = cam.normalize(&px);
                let back = cam.project(&n);
                assert!((back - px).norm() < 1e-6, "{px} -> {n} -> {back}");
            }
        }
    }

    #[test]
    fn principal_point_maps_to_the_optical_axis() {
        let cam = CameraIntrinsics::default();
        let n = cam.normalize(&Vector2::new(cam.cx_px, cam.cy_px));
        assert!(n.norm() < 1e-15);
        assert!(cam.contains(&Vector2::new(10.0, 10.0), 5.0));
        assert!(!cam.contains(&Vector2::new(3.0, 10.0), 5.0));
    }
}
