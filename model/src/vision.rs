//! The feature extractor's thresholds, as data: the controller's configuration carries
//! them (`[controller.vision]`); the extractor that applies them is `aerotouch-vision`.

use serde::{Deserialize, Serialize};

/// Extraction thresholds: `[controller.vision]` in a scenario file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    /// The largest motion of a point between consecutive frames that is believed, px.
    pub max_jump_px: f64,
    /// Least grey-level difference between print and board, DN.
    pub min_contrast_dn: f64,
    /// Markers: least dark area of one marker, px².
    pub min_marker_area_px: f64,
    /// Markers: least minor/major axis ratio of a marker's ellipse (0.5 ≈ 60° of view).
    pub min_axis_ratio: f64,
    /// Markers: largest distance of the blob's outline from its fitted ellipse, px, on
    /// top of 5 % of the minor semi-axis.
    pub max_outline_residual_px: f64,
    /// Markers: largest relative difference between a marker's dark area and the area
    /// the board's homography predicts for it.
    pub max_area_error: f64,
    /// Grid and ArUco: half-size of the `cornerSubPix` window, px (at most; smaller
    /// when the print is small in the image).
    pub corner_window_px: i32,
}

impl Default for VisionConfig {
    fn default() -> Self {
        VisionConfig {
            max_jump_px: 60.0,
            min_contrast_dn: 25.0,
            min_marker_area_px: 12.0,
            min_axis_ratio: 0.5,
            max_outline_residual_px: 1.2,
            max_area_error: 0.08,
            corner_window_px: 5,
        }
    }
}

impl VisionConfig {
    pub fn validate(&self, prefix: &str) -> Result<(), aerotouch_proto::validate::Invalid> {
        use aerotouch_proto::validate::{ensure, positive};
        let key = |k: &str| format!("{prefix}.{k}");
        positive(&key("max_jump_px"), &[self.max_jump_px])?;
        positive(&key("min_contrast_dn"), &[self.min_contrast_dn])?;
        positive(&key("min_marker_area_px"), &[self.min_marker_area_px])?;
        ensure(
            self.min_axis_ratio > 0.0 && self.min_axis_ratio <= 1.0,
            &key("min_axis_ratio"),
            self.min_axis_ratio,
            "must be in (0, 1]",
        )?;
        positive(&key("max_outline_residual_px"), &[self.max_outline_residual_px])?;
        positive(&key("max_area_error"), &[self.max_area_error])?;
        ensure(
            (2..=20).contains(&self.corner_window_px),
            &key("corner_window_px"),
            self.corner_window_px,
            "must be in 2..=20",
        )?;
        Ok(())
    }
}
