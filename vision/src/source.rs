//! Camera sources behind one trait: a V4L2 camera through OpenCV's `VideoCapture`, a
//! directory of image files, and (in `aerotouch-sim`) the simulator's renderer.

use aerotouch_model::image::GrayImage;
use opencv::core::{Mat, MatTraitConst, MatTraitConstManual};
use opencv::prelude::*;
use opencv::{imgcodecs, imgproc, videoio};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// One frame from a source.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Capture time on the source's clock, s.
    pub capture_time_s: f64,
    pub image: GrayImage,
    /// What the frame is (a file name, a frame number).
    pub label: String,
}

#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{0}")]
    Open(String),
    #[error("{label}: {message}")]
    Frame { label: String, message: String },
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

/// Something that produces camera frames. `Ok(None)` is the end of the stream.
pub trait FrameSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError>;
    /// A short description for logs ("v4l2 /dev/video0 752×480").
    fn describe(&self) -> String;
}

/// Any OpenCV image as 8-bit grey (colour is converted, deeper images are rejected).
pub fn to_gray(mat: &Mat, label: &str) -> Result<GrayImage, SourceError> {
    let frame_err = |message: String| SourceError::Frame {
        label: label.to_string(),
        message,
    };
    if mat.empty() {
        return Err(frame_err("empty image".into()));
    }
    if mat.depth() != opencv::core::CV_8U {
        return Err(frame_err(format!(
            "unsupported pixel depth (OpenCV type {})",
            mat.typ()
        )));
    }
    let mut gray = Mat::default();
    let src = match mat.channels() {
        1 => mat,
        3 => {
            imgproc::cvt_color_def(mat, &mut gray, imgproc::COLOR_BGR2GRAY)?;
            &gray
        }
        4 => {
            imgproc::cvt_color_def(mat, &mut gray, imgproc::COLOR_BGRA2GRAY)?;
            &gray
        }
        n => return Err(frame_err(format!("unsupported channel count {n}"))),
    };
    let continuous = if src.is_continuous() {
        src.clone()
    } else {
        src.try_clone()?
    };
    let bytes = continuous.data_bytes()?.to_vec();
    GrayImage::from_pixels(src.cols() as u32, src.rows() as u32, bytes).map_err(|e| frame_err(e.to_string()))
}

/// The image files of a directory, in name order: PNG, JPEG, BMP, TIFF, PGM/PPM.
#[derive(Debug)]
pub struct ImageDir {
    dir: PathBuf,
    files: Vec<PathBuf>,
    next: usize,
    /// Seconds between frames, for the capture times (files have none).
    period_s: f64,
}

pub const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg", "bmp", "tif", "tiff", "pgm", "ppm", "pnm"];

impl ImageDir {
    pub fn open(dir: &Path, period_s: f64) -> Result<Self, SourceError> {
        let entries =
            std::fs::read_dir(dir).map_err(|e| SourceError::Open(format!("cannot read {}: {e}", dir.display())))?;
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_file()
                    && p.extension()
                        .and_then(|e| e.to_str())
                        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            })
            .collect();
        files.sort();
        Ok(ImageDir {
            dir: dir.to_path_buf(),
            files,
            next: 0,
            period_s,
        })
    }

    pub fn len(&self) -> usize {
        self.files.len()
    }

    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }
}

impl FrameSource for ImageDir {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let Some(path) = self.files.get(self.next) else {
            return Ok(None);
        };
        let index = self.next;
        self.next += 1;
        let label = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        // OpenCV throws on some corrupt files (a header claiming a huge image): that
        // file is unreadable, the directory goes on.
        let mat = imgcodecs::imread(path, imgcodecs::IMREAD_UNCHANGED).map_err(|e| SourceError::Frame {
            label: label.clone(),
            message: e.message.clone(),
        })?;
        if mat.empty() {
            return Err(SourceError::Frame {
                label,
                message: "not a readable image".into(),
            });
        }
        Ok(Some(Frame {
            capture_time_s: index as f64 * self.period_s,
            image: to_gray(&mat, &label)?,
            label,
        }))
    }

    fn describe(&self) -> String {
        format!("{} image files in {}", self.files.len(), self.dir.display())
    }
}

/// A V4L2 camera (`/dev/videoN`) through OpenCV's `VideoCapture`.
pub struct V4l2Camera {
    device: String,
    capture: videoio::VideoCapture,
    started: Instant,
    frames: u64,
}

impl std::fmt::Debug for V4l2Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "V4l2Camera({})", self.device)
    }
}

impl V4l2Camera {
    /// Opens `/dev/videoN` (or `N`) and asks for this size and rate.
    pub fn open(device: &str, width_px: u32, height_px: u32, rate_hz: f64) -> Result<Self, SourceError> {
        let index: i32 = device
            .trim_start_matches("/dev/video")
            .parse()
            .map_err(|_| SourceError::Open(format!("`{device}` is not /dev/videoN or N")))?;
        let path = format!("/dev/video{index}");
        if !Path::new(&path).exists() {
            return Err(SourceError::Open(format!("no camera at {path}")));
        }
        let mut capture = videoio::VideoCapture::new(index, videoio::CAP_V4L2)?;
        if !capture.is_opened()? {
            return Err(SourceError::Open(format!("OpenCV could not open {path} with V4L2")));
        }
        capture.set(videoio::CAP_PROP_FRAME_WIDTH, f64::from(width_px))?;
        capture.set(videoio::CAP_PROP_FRAME_HEIGHT, f64::from(height_px))?;
        capture.set(videoio::CAP_PROP_FPS, rate_hz)?;
        Ok(V4l2Camera {
            device: path,
            capture,
            started: Instant::now(),
            frames: 0,
        })
    }
}

impl FrameSource for V4l2Camera {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        let mut mat = Mat::default();
        if !self.capture.read(&mut mat)? {
            return Ok(None);
        }
        let capture_time_s = self.started.elapsed().as_secs_f64();
        let label = format!("{} frame {}", self.device, self.frames);
        self.frames += 1;
        Ok(Some(Frame {
            capture_time_s,
            image: to_gray(&mat, &label)?,
            label,
        }))
    }

    fn describe(&self) -> String {
        format!("v4l2 {}", self.device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{Scalar, Vector, CV_8UC3};

    #[test]
    fn image_dir_reads_sorted_files_and_reports_bad_ones() {
        let dir = std::env::temp_dir().join(format!("aerotouch-imagedir-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let colour = Mat::new_rows_cols_with_default(4, 6, CV_8UC3, Scalar::new(10.0, 20.0, 30.0, 0.0)).expect("mat");
        imgcodecs::imwrite(dir.join("b.png"), &colour, &Vector::new()).expect("write");
        imgcodecs::imwrite(dir.join("a.png"), &colour, &Vector::new()).expect("write");
        std::fs::write(dir.join("c.jpg"), b"not a jpeg").expect("write");
        std::fs::write(dir.join("notes.txt"), b"ignored").expect("write");
        let mut src = ImageDir::open(&dir, 0.05).expect("open");
        assert_eq!(src.len(), 3);
        let a = src.next_frame().expect("a").expect("frame");
        assert_eq!(
            (a.label.as_str(), a.image.width_px(), a.image.height_px()),
            ("a.png", 6, 4)
        );
        // BGR (10, 20, 30) → grey 0.114·10 + 0.587·20 + 0.299·30 ≈ 22.
        assert_eq!(a.image.get(0, 0), 22);
        let b = src.next_frame().expect("b").expect("frame");
        assert_eq!(b.capture_time_s, 0.05);
        let err = src.next_frame().expect_err("c is not an image");
        assert!(err.to_string().starts_with("c.jpg"), "{err}");
        assert!(src.next_frame().expect("end").is_none());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_missing_camera_is_a_clear_error() {
        let err = V4l2Camera::open("/dev/video99", 752, 480, 20.0).expect_err("no such camera");
        assert_eq!(err.to_string(), "no camera at /dev/video99");
        let err = V4l2Camera::open("cam", 752, 480, 20.0).expect_err("bad name");
        assert!(err.to_string().contains("not /dev/videoN"));
    }
}
