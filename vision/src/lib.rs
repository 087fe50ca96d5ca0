//! Vision: the four point features from a camera image, with OpenCV.
//!
//! [`Extractor::extract`] takes one 8-bit frame and returns the four points in eq. 6's
//! order (bottom-left, top-left, top-right, bottom-right as the camera sees them), both
//! in pixels and undistorted normalized coordinates, or an explicit [`LossReason`]. It
//! never guesses: a point that fails a check makes the whole frame a loss.
//!
//! Per board kind ([`board::BoardKind`]):
//! - **markers**: dark discs. Tracking thresholds a window around each last point (Otsu),
//!   takes the blob's contour and fitted ellipse, then a grey-level centroid over the
//!   blob and its anti-aliased rim (unbiased by pixel noise: no clipping). The four
//!   centres give the board's homography; the homography gives each disc's image conic,
//!   whose area must match the measured dark area (a covered or clipped disc does not)
//!   and whose centre corrects the perspective offset between an ellipse's centroid and
//!   the projection of the circle's centre.
//! - **grid**: the four outermost inner corners of the checkerboard, found on the whole
//!   frame by `findChessboardCornersSB`, then tracked by `cornerSubPix` and checked to be
//!   X-corners (four alternating sectors around them).
//! - **aruco**: markers 0–3 by `aruco::detectMarkers` (in a window around the last
//!   board when tracking), corners refined by `cornerSubPix`; a marker's point is where
//!   its diagonals cross (a projective invariant: the projection of its centre).
//!
//! Every set is then checked as a whole: a convex quadrilateral in the expected order,
//! and (when the last frame was found) no point moved more than `max_jump_px`. A loss
//! drops the track; the next frame searches the whole image.

pub mod board;
mod corners;
mod markers;
pub mod source;

use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_model::image::{GrayImage, ImageSizeError};
use aerotouch_model::quad::order_points;
pub use aerotouch_model::vision::VisionConfig;
use board::{BoardKind, BoardSpec};
use nalgebra::{Matrix3, SMatrix, SVector, Vector2, Vector3};
use opencv::boxed_ref::BoxedRef;
use opencv::core::Mat;
use serde::Serialize;

/// Why a frame has no usable feature set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, thiserror::Error)]
#[serde(rename_all = "snake_case")]
pub enum LossReason {
    #[error("fewer than four features found")]
    TooFew,
    #[error("more candidates than one board explains")]
    Ambiguous,
    #[error("a feature touches the image or window border (partly out of view or covered)")]
    AtBorder,
    #[error("a marker's outline is not an ellipse (covered or merged with something)")]
    BadShape,
    #[error("a marker's area disagrees with the board's perspective (covered or clipped)")]
    AreaMismatch,
    #[error("too little contrast")]
    LowContrast,
    #[error("a corner is not an X-corner of the grid")]
    NotACorner,
    #[error("the four points are not a convex quadrilateral in board order")]
    BadLayout,
    #[error("a point jumped farther than max_jump_px since the last frame")]
    Jump,
}

impl LossReason {
    pub const ALL: [LossReason; 9] = [
        LossReason::TooFew,
        LossReason::Ambiguous,
        LossReason::AtBorder,
        LossReason::BadShape,
        LossReason::AreaMismatch,
        LossReason::LowContrast,
        LossReason::NotACorner,
        LossReason::BadLayout,
        LossReason::Jump,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            LossReason::TooFew => "too_few",
            LossReason::Ambiguous => "ambiguous",
            LossReason::AtBorder => "at_border",
            LossReason::BadShape => "bad_shape",
            LossReason::AreaMismatch => "area_mismatch",
            LossReason::LowContrast => "low_contrast",
            LossReason::NotACorner => "not_a_corner",
            LossReason::BadLayout => "bad_layout",
            LossReason::Jump => "jump",
        }
    }
}

/// Four points found in one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// Image pixels (distorted, as in the image), eq. 6's order.
    pub points_px: [Vector2<f64>; 4],
    /// Undistorted normalized coordinates, same order.
    pub points_norm: [Vector2<f64>; 4],
    /// Found by a whole-image search rather than by tracking.
    pub reacquired: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Extraction {
    Found(Detection),
    Lost(LossReason),
}

impl Extraction {
    pub fn points_px(&self) -> Option<[Vector2<f64>; 4]> {
        match self {
            Extraction::Found(d) => Some(d.points_px),
            Extraction::Lost(_) => None,
        }
    }
}

/// A frame the extractor cannot look at (as opposed to one without features).
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("image is {got_w}×{got_h} px but the camera intrinsics say {want_w}×{want_h}")]
    ImageSize {
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error(transparent)]
    Bytes(#[from] ImageSizeError),
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("{0}")]
    Config(String),
}

/// Frames seen and lost, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct VisionCounters {
    pub frames: u64,
    pub found: u64,
    pub reacquired: u64,
    /// Lost frames per [`LossReason::ALL`] entry.
    pub lost: [u64; 9],
}

impl VisionCounters {
    pub fn lost_total(&self) -> u64 {
        self.lost.iter().sum()
    }
}

/// One point candidate before the set checks: pixel position and its kind's evidence.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Candidate {
    px: Vector2<f64>,
    /// Markers: dark area, px². Corners: unused.
    area_px: f64,
    /// A size for the next tracking window, px (marker radius, square or marker side).
    size_px: f64,
    /// Its motion since the frame before, px: the tracker looks there next.
    motion_px: Vector2<f64>,
}

impl Candidate {
    /// Where the point should be in the next frame (constant image velocity).
    fn predicted(&self) -> Vector2<f64> {
        self.px + self.motion_px
    }
}

/// The feature extractor with its tracking state.
#[derive(Debug)]
pub struct Extractor {
    cfg: VisionConfig,
    board: BoardSpec,
    intrinsics: CameraIntrinsics,
    /// The last frame's candidates in board order, when it was found.
    track: Option<[Candidate; 4]>,
    aruco: Option<corners::Aruco>,
    scratch: Mat,
    counters: VisionCounters,
}

impl Extractor {
    pub fn new(cfg: VisionConfig, board: BoardSpec, intrinsics: CameraIntrinsics) -> Result<Self, VisionError> {
        cfg.validate("vision").map_err(|e| VisionError::Config(e.to_string()))?;
        board
            .validate("board")
            .map_err(|e| VisionError::Config(e.to_string()))?;
        intrinsics
            .validate("intrinsics")
            .map_err(|e| VisionError::Config(e.to_string()))?;
        let aruco = match board.kind {
            BoardKind::Aruco => Some(corners::Aruco::new()?),
            _ => None,
        };
        Ok(Extractor {
            cfg,
            board,
            intrinsics,
            track: None,
            aruco,
            scratch: Mat::default(),
            counters: VisionCounters::default(),
        })
    }

    pub fn board(&self) -> &BoardSpec {
        &self.board
    }

    pub fn counters(&self) -> &VisionCounters {
        &self.counters
    }

    /// Forgets the track: the next frame searches the whole image.
    pub fn reset(&mut self) {
        self.track = None;
    }

    /// Finds the four points in one frame.
    pub fn extract(&mut self, image: &GrayImage) -> Result<Extraction, VisionError> {
        let k = &self.intrinsics;
        if image.width_px() != k.width_px || image.height_px() != k.height_px {
            return Err(VisionError::ImageSize {
                got_w: image.width_px(),
                got_h: image.height_px(),
                want_w: k.width_px,
                want_h: k.height_px,
            });
        }
        let mat = Mat::new_rows_cols_with_data(image.height_px() as i32, image.width_px() as i32, image.pixels())?;
        let last = self.track.take();
        let mut result = match last {
            Some(ref prev) => self.find(&mat, image, Some(prev))?,
            None => Err(LossReason::TooFew),
        };
        let mut reacquired = false;
        if result.is_err() || last.is_none() {
            // Tracking failed or there was no track: search the whole frame.
            reacquired = true;
            result = self.find(&mat, image, None)?;
        }
        let outcome = result.and_then(|c| self.check_set(c, last.as_ref()));
        self.counters.frames += 1;
        Ok(match outcome {
            Ok((cands, detection)) => {
                self.track = Some(cands);
                self.counters.found += 1;
                if reacquired {
                    self.counters.reacquired += 1;
                }
                Extraction::Found(Detection {
                    reacquired,
                    ..detection
                })
            }
            Err(reason) => {
                let i = LossReason::ALL.iter().position(|r| *r == reason).unwrap_or(0);
                self.counters.lost[i] += 1;
                Extraction::Lost(reason)
            }
        })
    }

    /// The kind-specific search: four candidates in board order, or why not.
    fn find(
        &mut self,
        mat: &BoxedRef<'_, Mat>,
        image: &GrayImage,
        prev: Option<&[Candidate; 4]>,
    ) -> Result<Result<[Candidate; 4], LossReason>, VisionError> {
        match self.board.kind {
            BoardKind::Markers => markers::find(
                &self.cfg,
                &self.board,
                &self.intrinsics,
                mat,
                image,
                prev,
                &mut self.scratch,
            ),
            BoardKind::Grid => corners::find_grid(&self.cfg, &self.board, &self.intrinsics, mat, image, prev),
            BoardKind::Aruco => {
                let aruco = self
                    .aruco
                    .as_mut()
                    .ok_or_else(|| VisionError::Config("no ArUco detector".into()))?;
                aruco.find(&self.cfg, &self.intrinsics, mat, image, prev)
            }
        }
    }

    /// Whole-set checks; returns the candidates to track and the detection.
    fn check_set(
        &self,
        cands: [Candidate; 4],
        last: Option<&[Candidate; 4]>,
    ) -> Result<([Candidate; 4], Detection), LossReason> {
        let k = &self.intrinsics;
        let norm = cands.map(|c| k.normalize(&c.px));
        // The candidates are in board order already; the geometric order must agree.
        let ordered = order_points(&norm).map_err(|_| LossReason::BadLayout)?;
        if ordered != norm {
            return Err(LossReason::BadLayout);
        }
        if let Some(last) = last {
            if cands
                .iter()
                .zip(last)
                .any(|(c, l)| (c.px - l.px).norm() > self.cfg.max_jump_px)
            {
                return Err(LossReason::Jump);
            }
        }
        let (points_norm, mut cands) = match self.board.kind {
            BoardKind::Markers => markers::correct(&self.cfg, &self.board, k, cands, norm)?,
            _ => (norm, cands),
        };
        for (i, c) in cands.iter_mut().enumerate() {
            c.motion_px = last.map_or(Vector2::zeros(), |l| c.px - l[i].px);
        }
        let points_px = points_norm.map(|p| k.project(&p));
        Ok((
            cands,
            Detection {
                points_px,
                points_norm,
                reacquired: false,
            },
        ))
    }
}

/// The homography H with [x, y, 1]ᵀ ∝ H·[X, Y, 1]ᵀ from four correspondences
/// board (X, Y) → image (x, y), by the 8×8 DLT with h33 = 1.
pub fn homography(board: &[[f64; 2]; 4], image: &[Vector2<f64>; 4]) -> Option<Matrix3<f64>> {
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for (i, (q, p)) in board.iter().zip(image).enumerate() {
        let (bx, by) = (q[0], q[1]);
        a.set_row(
            2 * i,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[bx, by, 1.0, 0.0, 0.0, 0.0, -bx * p.x, -by * p.x]),
        );
        a.set_row(
            2 * i + 1,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[0.0, 0.0, 0.0, bx, by, 1.0, -bx * p.y, -by * p.y]),
        );
        b[2 * i] = p.x;
        b[2 * i + 1] = p.y;
    }
    let h = a.lu().solve(&b)?;
    Some(Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0))
}

/// Applies a homography to a board point.
pub fn apply(h: &Matrix3<f64>, q: [f64; 2]) -> Vector2<f64> {
    let v = h * Vector3::new(q[0], q[1], 1.0);
    Vector2::new(v.x / v.z, v.y / v.z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn homography_maps_its_four_points_and_is_projective() {
        let board = [[-0.07, -0.07], [-0.07, 0.07], [0.07, 0.07], [0.07, -0.07]];
        let truth = Matrix3::new(2.1, 0.3, 0.05, -0.2, 1.9, -0.02, 0.4, -0.3, 1.0);
        let image = board.map(|q| apply(&truth, q));
        let h = homography(&board, &image).expect("solvable");
        for q in [[0.0, 0.0], [0.03, -0.05], [0.2, 0.1]] {
            assert!((apply(&h, q) - apply(&truth, q)).norm() < 1e-12);
        }
        let degenerate = [Vector2::zeros(); 4];
        assert!(homography(&board, &degenerate).is_none());
    }
}
