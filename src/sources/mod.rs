//! Frame sources: the native recorded-sequence format and the layouts users already have (Replica in
//! the NICE-SLAM layout, ScanNet exports, TUM RGB-D). All sit behind [`FrameSource`] and are read ahead
//! on a worker thread over a bounded channel ([`spawn_reader`]).

pub mod native;
pub mod read;
pub mod recorded;
pub mod replica;
pub mod scannet;
pub mod tum;

use dgsg_components::config::SourceConfig;
use dgsg_components::{FeedItem, Frame, FrameFeed, Intrinsics, SessionMode};
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;

/// What went wrong reading a source. Every variant names the file; parse errors also name the line.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    // The OS error is part of the message and deliberately not the error's `source()`: `{:#}` would print
    // it a second time ("Is a directory (os error 21): Is a directory (os error 21)").
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },
    #[error("{path}: missing {what}")]
    Missing { path: PathBuf, what: String },
    #[error("{path}: no data lines (only blanks or comments), expected {expected}")]
    Empty { path: PathBuf, expected: String },
    #[error("{path}:{line}: {message}")]
    Parse { path: PathBuf, line: usize, message: String },
    #[error("{path}: cannot decode image: {message}")]
    Image { path: PathBuf, message: String },
    #[error("{path}: `{field}` is {found}, expected {expected}")]
    Format { path: PathBuf, field: String, found: String, expected: String },
    #[error(
        "{path}: not a recognised source layout (expected a dgsg sequence with sequence.json, a Replica folder with results/ and traj.txt, a ScanNet export with color/ depth/ pose/ intrinsic/, or a TUM RGB-D folder with rgb.txt, depth.txt and groundtruth.txt)"
    )]
    UnknownLayout { path: PathBuf },
}

/// One item a source yields: a frame, or a frame it had to skip (counted, with the reason).
#[derive(Debug)]
pub enum SourceItem {
    Frame(Box<Frame>),
    Skipped { index: usize, reason: String },
}

/// A sequence of posed RGB-D frames of one session.
pub trait FrameSource: Send {
    /// One line for logs and `run.json`.
    fn describe(&self) -> String;
    /// Frames this source will yield or skip, when known.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn intrinsics(&self) -> Intrinsics;
    /// The next frame; `None` at the end. An error ends the source.
    fn next_item(&mut self) -> Option<Result<SourceItem, SourceError>>;
}

/// One session of a recording, ready to replay.
pub struct Session {
    pub name: String,
    pub mode: SessionMode,
    pub source: Box<dyn FrameSource>,
}

/// Opens whatever layout `path` holds. A native sequence gives one session per recorded session, the
/// other layouts give a single mapping session.
pub fn open(path: &Path, config: &SourceConfig) -> Result<Vec<Session>, SourceError> {
    let sessions = open_all(path, config)?;
    if config.sessions.is_empty() {
        return Ok(sessions);
    }
    let available: Vec<String> = sessions.iter().map(|s| s.name.clone()).collect();
    if let Some(unknown) = config.sessions.iter().find(|n| !available.contains(n)) {
        return Err(SourceError::Format {
            path: path.to_path_buf(),
            field: "source.sessions".into(),
            found: format!("\"{unknown}\""),
            expected: format!("one of the recording's sessions: {}", available.join(", ")),
        });
    }
    Ok(sessions.into_iter().filter(|s| config.sessions.contains(&s.name)).collect())
}

fn open_all(path: &Path, config: &SourceConfig) -> Result<Vec<Session>, SourceError> {
    if path.join(crate::sequence::MANIFEST).is_file() {
        return native::open_sessions(path, config);
    }
    let single = |source: Box<dyn FrameSource>, name: &str| {
        Ok(vec![Session { name: name.to_string(), mode: SessionMode::Mapping, source }])
    };
    if path.join("traj.txt").is_file() && path.join("results").is_dir() {
        return single(Box::new(replica::open(path, config)?), "replica");
    }
    if path.join("color").is_dir() && path.join("pose").is_dir() {
        return single(Box::new(scannet::open(path, config)?), "scannet");
    }
    if path.join("rgb.txt").is_file() && path.join("depth.txt").is_file() {
        return single(Box::new(tum::open(path, config)?), "tum");
    }
    if !path.exists() {
        return Err(SourceError::Io {
            path: path.to_path_buf(),
            error: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
        });
    }
    Err(SourceError::UnknownLayout { path: path.to_path_buf() })
}

/// A running reader thread and the feed it fills.
pub struct Reader {
    pub feed: FrameFeed,
    pub handle: JoinHandle<()>,
}

/// Reads `source` on a worker thread, `read_ahead` frames ahead of the loop, passing over the first
/// `first_frame` entries, keeping every `stride`-th frame after them and stopping after `max_frames` kept
/// frames (0: all). The thread ends when the source ends, fails
/// or the receiving side is dropped.
pub fn spawn_reader(mut source: Box<dyn FrameSource>, config: &SourceConfig) -> Reader {
    let (sender, receiver) = crossbeam_channel::bounded(config.read_ahead.max(1) as usize);
    let stride = config.stride.max(1) as usize;
    let max_frames = config.max_frames as usize;
    let first_frame = config.first_frame as usize;
    let handle = std::thread::Builder::new()
        .name("dgsg-reader".into())
        .spawn(move || {
            let mut position = 0usize;
            let mut kept = 0usize;
            let mut passed = 0usize;
            while let Some(item) = source.next_item() {
                if passed < first_frame && item.is_ok() {
                    passed += 1;
                    continue;
                }
                let keep = position.is_multiple_of(stride);
                position += 1;
                let message = match item {
                    Ok(SourceItem::Frame(frame)) => {
                        if !keep {
                            continue;
                        }
                        kept += 1;
                        FeedItem::Frame(frame)
                    }
                    Ok(SourceItem::Skipped { index, reason }) => FeedItem::Skipped { index, reason },
                    Err(e) => {
                        let _ = sender.send(FeedItem::Failed(e.to_string()));
                        return;
                    }
                };
                if sender.send(message).is_err() {
                    return;
                }
                if max_frames > 0 && kept >= max_frames {
                    return;
                }
            }
        })
        .expect("spawning the reader thread");
    Reader { feed: FrameFeed { receiver }, handle }
}
