//! Camera frames from video files (LeRobot's `"dtype": "video"` features: AV1 or H.264 in MP4), decoded with
//! OpenCV's videoio module on its FFmpeg backend.
//!
//! Frames are chosen the way LeRobot's own decoder chooses them: for each row's timestamp the frame whose
//! presentation time is nearest, which must lie within the tolerance (LeRobot's default 1e-4 s); a
//! timestamp with no frame that close is a bad-input error naming the file, episode and timestamp.
//!
//! Colour: FFmpeg's swscale converts the stream's `yuv420p` to packed BGR (BT.601 coefficients for
//! streams that do not say otherwise, limited range, bicubic chroma upsampling) and we swap to RGB; that is
//! the conversion PyAV's `frame.to_ndarray(format="rgb24")` makes, and the tests compare every pixel
//! with PyAV's decode of the same file. OpenCV's presentation time (`CAP_PROP_POS_MSEC`) counts from the
//! stream's start time, which is 0 in the files LeRobot (PyAV) writes. Measured on Debian's OpenCV 4.6:
//! the last frame of a stream (the one the decoder gives back when it is drained at the end) comes with no
//! presentation time and reads as 0 ms; a time that does not increase is therefore taken as one frame
//! period (`1 / CAP_PROP_FPS`) after the frame before it.
//!
//! Decoding goes forward only. A file holding many episodes (LeRobot v3) keeps its decoder open between
//! episodes ([`VideoDecoders`]), so episodes read in order decode the file once; an episode further
//! ahead than [`SEEK_AHEAD_S`] seeks (to a keyframe before it) instead of decoding the gap, and one
//! behind every open decoder opens the file again.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use opencv::core::{Mat, MatTraitConst, MatTraitConstManual, CV_8UC3};
use opencv::videoio::{self, VideoCapture, VideoCaptureTrait, VideoCaptureTraitConst};

use crate::episode::CameraFrames;
use crate::error::{PipelineError, Result};

/// LeRobot's default tolerance between a row's timestamp and its frame's presentation time.
pub const DEFAULT_TOLERANCE_S: f64 = 1e-4;
/// An open decoder this far (seconds) or more before an episode's first frame seeks instead of decoding.
pub const SEEK_AHEAD_S: f64 = 4.0;
/// Open decoders kept at most (the least recently used is closed first).
const KEEP_OPEN: usize = 8;

/// What decoded the frames, for the data card.
pub fn decoder_name() -> String {
    format!(
        "OpenCV {}.{}.{} videoio (FFmpeg backend)",
        opencv::core::CV_VERSION_MAJOR,
        opencv::core::CV_VERSION_MINOR,
        opencv::core::CV_VERSION_REVISION
    )
}

fn bad(path: &Path, episode: &str, reason: impl Into<String>) -> PipelineError {
    PipelineError::input(path, Some(episode), reason)
}

/// One open file, positioned after the last frame it grabbed.
struct Cursor {
    path: PathBuf,
    capture: VideoCapture,
    /// Presentation time (s) of the frame last grabbed; `None` before the first.
    last: Option<f64>,
    /// The frame last grabbed has been kept by an episode (so it is not taken twice).
    used: bool,
    ended: bool,
    stamp: u64,
    /// Seconds per frame, from the stream's frame rate.
    period: f64,
    /// The decoded frame (BGR), reused so each frame costs no allocation.
    frame: Mat,
}

impl Cursor {
    fn open(path: &Path, episode: &str) -> Result<Cursor> {
        let name = path
            .to_str()
            .ok_or_else(|| bad(path, episode, "the video path is not valid UTF-8"))?;
        let capture = VideoCapture::from_file(name, videoio::CAP_FFMPEG)
            .map_err(|e| bad(path, episode, format!("cannot open the video: {e}")))?;
        let opened = capture
            .is_opened()
            .map_err(|e| bad(path, episode, format!("cannot open the video: {e}")))?;
        if !opened {
            return Err(bad(
                path,
                episode,
                "cannot open the video (missing, truncated or not a video FFmpeg can read)",
            ));
        }
        let fps = capture
            .get(videoio::CAP_PROP_FPS)
            .map_err(|e| bad(path, episode, format!("no frame rate: {e}")))?;
        Ok(Cursor {
            path: path.to_path_buf(),
            capture,
            last: None,
            used: false,
            ended: false,
            stamp: 0,
            period: if fps > 0.0 { 1.0 / fps } else { 0.0 },
            frame: Mat::default(),
        })
    }

    /// Grabs the next frame (decoded, not yet converted); false at the end of the stream.
    fn grab(&mut self, episode: &str) -> Result<bool> {
        let grabbed = self
            .capture
            .grab()
            .map_err(|e| bad(&self.path, episode, format!("cannot decode the video: {e}")))?;
        if !grabbed {
            self.ended = true;
            return Ok(false);
        }
        let ms = self
            .capture
            .get(videoio::CAP_PROP_POS_MSEC)
            .map_err(|e| bad(&self.path, episode, format!("no presentation time: {e}")))?;
        let reported = ms / 1000.0;
        self.last = Some(match self.last {
            // The drained last frame has no presentation time (see the module notes).
            Some(before) if reported <= before => before + self.period,
            _ => reported,
        });
        self.used = false;
        Ok(true)
    }

    /// Appends the frame last grabbed to `out` as RGB rows; its (height, width).
    fn retrieve_into(&mut self, out: &mut Vec<u8>, episode: &str) -> Result<(usize, usize)> {
        let frame = &mut self.frame;
        let ok = self
            .capture
            .retrieve(frame, 0)
            .map_err(|e| bad(&self.path, episode, format!("cannot decode the video: {e}")))?;
        if !ok || frame.typ() != CV_8UC3 || !frame.is_continuous() {
            return Err(bad(
                &self.path,
                episode,
                "the decoder returned no 8-bit colour frame",
            ));
        }
        let (height, width) = (frame.rows() as usize, frame.cols() as usize);
        let bgr = frame
            .data_bytes()
            .map_err(|e| bad(&self.path, episode, format!("cannot read the frame: {e}")))?;
        let start = out.len();
        out.resize(start + bgr.len(), 0);
        for (rgb, bgr) in out[start..].chunks_exact_mut(3).zip(bgr.chunks_exact(3)) {
            rgb[0] = bgr[2];
            rgb[1] = bgr[1];
            rgb[2] = bgr[0];
        }
        Ok((height, width))
    }

    /// Asks the decoder to continue from a keyframe at or before `seconds`.
    fn seek_before(&mut self, seconds: f64, episode: &str) -> Result<()> {
        self.capture
            .set(videoio::CAP_PROP_POS_MSEC, (seconds.max(0.0)) * 1000.0)
            .map_err(|e| {
                bad(
                    &self.path,
                    episode,
                    format!("cannot seek in the video: {e}"),
                )
            })?;
        self.last = None;
        self.used = false;
        Ok(())
    }
}

/// Open video decoders shared by the episodes of a source (one per file and reader at a time).
#[derive(Default)]
pub struct VideoDecoders {
    open: Mutex<(Vec<Cursor>, u64)>,
}

impl VideoDecoders {
    /// An open decoder of `path` that has not passed `first`, the nearest one; else a new one.
    fn take(&self, path: &Path, first: f64, tolerance: f64, episode: &str) -> Result<Cursor> {
        let taken = {
            let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
            let best = open
                .0
                .iter()
                .enumerate()
                .filter(|(_, c)| c.path == path && c.last.is_none_or(|t| t < first - tolerance))
                .max_by(|a, b| {
                    let at = |c: &Cursor| c.last.unwrap_or(f64::NEG_INFINITY);
                    at(a.1).total_cmp(&at(b.1))
                })
                .map(|(i, _)| i);
            best.map(|i| open.0.swap_remove(i))
        };
        match taken {
            Some(cursor) => Ok(cursor),
            None => Cursor::open(path, episode),
        }
    }

    fn keep(&self, mut cursor: Cursor) {
        if cursor.ended {
            return;
        }
        let mut open = self.open.lock().unwrap_or_else(|e| e.into_inner());
        open.1 += 1;
        cursor.stamp = open.1;
        open.0.push(cursor);
        if open.0.len() > KEEP_OPEN {
            if let Some(oldest) = (0..open.0.len()).min_by_key(|&i| open.0[i].stamp) {
                open.0.swap_remove(oldest);
            }
        }
    }

    /// The frames of `camera` at `timestamps` (seconds in the file's own time line, increasing) from the
    /// video at `path`. `keep_open`: the file holds later episodes too, so its decoder stays open.
    pub fn frames_at(
        &self,
        path: &Path,
        episode: &str,
        camera: &str,
        timestamps: &[f64],
        tolerance: f64,
        keep_open: bool,
    ) -> Result<CameraFrames> {
        let Some(&first) = timestamps.first() else {
            return Err(bad(path, episode, format!("{camera}: no timestamps")));
        };
        if let Some(w) = timestamps
            .windows(2)
            .find(|w| w[1] <= w[0] || w[1].is_nan())
        {
            return Err(bad(
                path,
                episode,
                format!(
                    "{camera}: timestamps must increase, found {} then {}",
                    w[0], w[1]
                ),
            ));
        }
        let mut cursor = self.take(path, first, tolerance, episode)?;
        // Far ahead of the decoder (or of the start of a fresh one): seek rather than decode the gap.
        if first - cursor.last.unwrap_or(0.0) > SEEK_AHEAD_S {
            cursor.seek_before(first - 1.0, episode)?;
        }
        let frames = match read_frames(&mut cursor, episode, camera, timestamps, tolerance) {
            Ok(frames) => frames?,
            // A seek that landed past the first frame: decode from the start instead.
            Err(Overshot) => {
                tracing::debug!(
                    "{}: a seek landed past {first:.6} s; decoding from the start",
                    path.display()
                );
                let mut fresh = Cursor::open(path, episode)?;
                let frames = match read_frames(&mut fresh, episode, camera, timestamps, tolerance) {
                    Ok(frames) => frames?,
                    Err(Overshot) => {
                        return Err(bad(
                            path,
                            episode,
                            format!(
                                "{camera}: the video's first frame comes after row 0's timestamp {first:.6} s"
                            ),
                        ))
                    }
                };
                cursor = fresh;
                frames
            }
        };
        if keep_open {
            self.keep(cursor);
        }
        Ok(frames)
    }
}

/// The cursor was already past the first timestamp (only possible right after a seek).
struct Overshot;

fn read_frames(
    cursor: &mut Cursor,
    episode: &str,
    camera: &str,
    timestamps: &[f64],
    tolerance: f64,
) -> std::result::Result<Result<CameraFrames>, Overshot> {
    let path = cursor.path.clone();
    let mut pixels = Vec::new();
    let mut size: Option<(usize, usize)> = None;
    let mut previous: Option<f64> = None;
    for (row, &wanted) in timestamps.iter().enumerate() {
        // Advance to the first frame not yet taken that is not more than `tolerance` early.
        let at = loop {
            if let Some(t) = cursor
                .last
                .filter(|&t| !cursor.used && t >= wanted - tolerance)
            {
                break t;
            }
            previous = cursor.last.or(previous);
            match cursor.grab(episode) {
                Ok(true) => {}
                Ok(false) => {
                    let ended = previous.map_or("before its first frame".to_string(), |t| {
                        format!("after its frame at {t:.6} s")
                    });
                    return Ok(Err(bad(
                        &path,
                        episode,
                        format!(
                            "{camera}: the video ends {ended}, before the frame of row {row} (timestamp {wanted:.6} s)"
                        ),
                    )));
                }
                Err(e) => return Ok(Err(e)),
            }
        };
        if (at - wanted).abs() > tolerance {
            if previous.is_none() {
                // No earlier frame was seen: a seek overshot, or the video starts late.
                return Err(Overshot);
            }
            let before = previous.map_or("none".to_string(), |t| format!("{t:.6} s"));
            return Ok(Err(bad(
                &path,
                episode,
                format!(
                    "{camera}: no frame within {tolerance} s of row {row}'s timestamp {wanted:.6} s (the nearest frames are at {before} and {at:.6} s)"
                ),
            )));
        }
        let (height, width) = match cursor.retrieve_into(&mut pixels, episode) {
            Ok(size) => size,
            Err(e) => return Ok(Err(e)),
        };
        if row == 0 {
            pixels.reserve(timestamps.len().saturating_sub(1) * height * width * 3);
        }
        cursor.used = true;
        match size {
            None => size = Some((height, width)),
            Some(first) if first != (height, width) => {
                return Ok(Err(bad(
                    &path,
                    episode,
                    format!(
                        "{camera}: frame of row {row} is {height}×{width}, the first is {}×{}",
                        first.0, first.1
                    ),
                )))
            }
            _ => {}
        }
    }
    let (height, width) = size.unwrap_or((0, 0));
    Ok(Ok(CameraFrames {
        name: camera.to_string(),
        height,
        width,
        pixels,
    }))
}
