//! The feature extractor's thresholds, as data: the controller's configuration carries
//! them (`[controller.vision]`); the extractor that applies them is `aerotouch-vision`.

use aerotouch_proto::param::Spec;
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
    pub const PARAMS: &'static [Spec] = &[
        Spec::positive("max_jump_px", "px").fixed(),
        Spec::positive("min_contrast_dn", "DN").fixed(),
        Spec::positive("min_marker_area_px", "px²").fixed(),
        Spec::within("min_axis_ratio", "", 0.0, 1.0).open_below().fixed(),
        Spec::positive("max_outline_residual_px", "px").fixed(),
        Spec::positive("max_area_error", "").fixed(),
        Spec::within("corner_window_px", "px", 2.0, 20.0).fixed(),
    ];

    pub fn validate(&self, prefix: &str) -> Result<(), aerotouch_proto::validate::Invalid> {
        aerotouch_proto::param::check(prefix, self, &[("", Self::PARAMS)])
    }
}
