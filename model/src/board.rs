//! The board the camera looks at: which pattern, and where its four feature points are.
//!
//! Board coordinates are as a viewer in front of the board sees it: x to the right, y up,
//! metres, origin at the centre of the four feature points. The feature points are the
//! corners of a `marker_spacing_m` rectangle, in eq. 6's order: bottom-left, top-left,
//! top-right, bottom-right. The simulator draws this board; the extractor looks for it.
//! The ArUco dictionary its markers come from is OpenCV's, in `aerotouch-vision`.

use aerotouch_proto::param::{self, Spec};
use aerotouch_proto::validate::{ensure, Invalid};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoardKind {
    /// Four round dark markers at the rectangle's corners (paper Fig. 5a). Feature point:
    /// the marker's centre.
    Markers,
    /// A checkerboard of `grid_square_m` squares (paper Fig. 5b). Feature points: its four
    /// outermost inner corners (X-corners), which span the rectangle.
    Grid,
    /// Four ArUco markers (dictionary 4×4_50, ids 0–3 in eq. 6's order) centred on the
    /// rectangle's corners. Feature point: the marker's centre, where its diagonals cross.
    Aruco,
}

impl BoardKind {
    pub fn as_str(self) -> &'static str {
        match self {
            BoardKind::Markers => "markers",
            BoardKind::Grid => "grid",
            BoardKind::Aruco => "aruco",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoardSpec {
    pub kind: BoardKind,
    /// Width and height of the feature rectangle (centre to centre, corner to corner), m.
    pub marker_spacing_m: [f64; 2],
    /// Round markers: radius, m.
    pub marker_radius_m: f64,
    /// Grid: side of one square, m. The spacing must be a whole number of squares (at
    /// least 2); the board has one more square beyond the feature corners on every side.
    pub grid_square_m: f64,
    /// ArUco: side of one marker including its black border, m.
    pub aruco_side_m: f64,
    /// Reflectance of the print relative to the white board (1 = white).
    pub ink_albedo: f64,
}

impl Default for BoardSpec {
    fn default() -> Self {
        BoardSpec {
            kind: BoardKind::Markers,
            marker_spacing_m: [0.14, 0.14],
            marker_radius_m: 0.012,
            grid_square_m: 0.035,
            aruco_side_m: 0.05,
            ink_albedo: 0.08,
        }
    }
}

/// ArUco cells per side: 4 data bits and a one-cell black border on each side.
pub const ARUCO_CELLS: usize = 6;

impl BoardSpec {
    /// The ink's albedo below 0.7: the print must be clearly darker than the board.
    pub const PARAMS: &'static [Spec] = &[
        Spec::positive("marker_spacing_m", "m").fixed(),
        Spec::positive("marker_radius_m", "m").fixed(),
        Spec::positive("grid_square_m", "m").fixed(),
        Spec::positive("aruco_side_m", "m").fixed(),
        Spec::within("ink_albedo", "", 0.0, 0.7).open_above().fixed(),
    ];

    /// The four feature points in board coordinates, eq. 6's order.
    pub fn feature_points_m(&self) -> [[f64; 2]; 4] {
        let [w, h] = self.marker_spacing_m;
        [
            [-0.5 * w, -0.5 * h],
            [-0.5 * w, 0.5 * h],
            [0.5 * w, 0.5 * h],
            [0.5 * w, -0.5 * h],
        ]
    }

    /// Grid: squares along x and y (the spacing in squares, plus one on each side).
    pub fn grid_squares(&self) -> [u32; 2] {
        self.marker_spacing_m
            .map(|s| (s / self.grid_square_m).round().max(1.0) as u32 + 2)
    }

    /// Checks every value; `prefix` names the table in errors (`world.board`).
    pub fn validate(&self, prefix: &str) -> Result<(), Invalid> {
        let key = |k: &str| format!("{prefix}.{k}");
        param::check(prefix, self, &[("", Self::PARAMS)])?;
        let min_side = self.marker_spacing_m[0].min(self.marker_spacing_m[1]);
        match self.kind {
            BoardKind::Markers => ensure(
                4.0 * self.marker_radius_m < min_side,
                &key("marker_radius_m"),
                self.marker_radius_m,
                "markers must be apart by more than their diameter",
            )?,
            BoardKind::Grid => {
                for s in self.marker_spacing_m {
                    let n = s / self.grid_square_m;
                    ensure(
                        (n - n.round()).abs() < 1e-6 && n.round() >= 2.0,
                        &key("grid_square_m"),
                        self.grid_square_m,
                        "marker_spacing_m must be a whole number (at least 2) of squares",
                    )?;
                }
            }
            BoardKind::Aruco => ensure(
                self.aruco_side_m < min_side,
                &key("aruco_side_m"),
                self.aruco_side_m,
                "markers must not overlap (side below the spacing)",
            )?,
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_needs_whole_squares() {
        let mut b = BoardSpec {
            kind: BoardKind::Grid,
            ..BoardSpec::default()
        };
        assert!(b.validate("world.board").is_ok());
        assert_eq!(b.grid_squares(), [6, 6]);
        b.grid_square_m = 0.03;
        let err = b.validate("world.board").unwrap_err();
        assert_eq!(err.key, "world.board.grid_square_m");
    }
}
