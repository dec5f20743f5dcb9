//! A Rerun sink for a live viewer that can never stall the run.
//!
//! Rerun's gRPC sink applies backpressure: when the viewer does not take messages (it never answered, went
//! away, or is slower than the run), its `send` blocks, and so, through the SDK's bounded channels, does
//! every `log` call of the Log stage, and its destructor waits for the viewer without bound. Here the gRPC
//! sink lives on a thread of its own behind a bounded queue: the run hands messages over without waiting,
//! messages that do not fit are dropped and counted (the viewer shows a gap, the run goes on), and flushes
//! wait at most [`FLUSH_TIMEOUT`]. When the sink is dropped the thread is left to finish on its own; it
//! ends with the process.

use rerun::log::LogMsg;
use rerun::sink::{GrpcSink, LogSink, SinkFlushError};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Messages queued for the viewer before new ones are dropped: a few seconds of a 30 Hz run (each frame
/// sends about ten messages), enough to ride out a slow moment of a live viewer.
const QUEUE_MESSAGES: usize = 1024;
/// The longest any flush waits for the viewer. A live viewer takes a run's tail in well under a second.
pub const FLUSH_TIMEOUT: Duration = Duration::from_secs(10);

enum Item {
    Message(Box<LogMsg>),
    Flush(crossbeam_channel::Sender<Result<(), SinkFlushError>>),
}

/// The non-blocking viewer sink; see the module documentation.
pub struct DetachedViewerSink {
    url: String,
    queue: crossbeam_channel::Sender<Item>,
    dropped: Arc<AtomicU64>,
}

impl DetachedViewerSink {
    /// A sink streaming to the viewer at `url` (`rerun+http://HOST:PORT/proxy`).
    pub fn new(url: &str) -> anyhow::Result<Self> {
        let uri: rerun::external::re_uri::ProxyUri =
            url.parse().map_err(|e| anyhow::anyhow!("--rerun connect:{url}: not a Rerun proxy URL: {e}"))?;
        let (queue, items) = crossbeam_channel::bounded::<Item>(QUEUE_MESSAGES);
        std::thread::Builder::new()
            .name("dgsg-rerun-viewer".into())
            .spawn(move || {
                let sink = GrpcSink::new(uri);
                for item in items {
                    match item {
                        Item::Message(message) => sink.send(*message),
                        Item::Flush(done) => {
                            let _ = done.send(sink.flush_blocking(FLUSH_TIMEOUT));
                        }
                    }
                }
                // The queue closed: the run is over. The gRPC sink's destructor may wait for the viewer
                // without bound; this thread ends with the process if it does.
                drop(sink);
            })
            .map_err(|e| anyhow::anyhow!("starting the Rerun viewer thread: {e}"))?;
        Ok(Self { url: url.to_string(), queue, dropped: Arc::new(AtomicU64::new(0)) })
    }

    /// The count of messages dropped because the viewer did not keep up, readable after the sink has gone
    /// into the recording stream.
    pub fn dropped_counter(&self) -> Arc<AtomicU64> {
        self.dropped.clone()
    }
}

impl LogSink for DetachedViewerSink {
    fn send(&self, msg: LogMsg) {
        if self.queue.try_send(Item::Message(Box::new(msg))).is_err()
            && self.dropped.fetch_add(1, Ordering::Relaxed) == 0
        {
            tracing::warn!(
                "the Rerun viewer at {} does not keep up; messages are dropped until it does (the run goes on)",
                self.url
            );
        }
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        let (done, result) = crossbeam_channel::bounded(1);
        let wait = timeout.min(FLUSH_TIMEOUT);
        self.queue.send_timeout(Item::Flush(done), wait).map_err(|_| SinkFlushError::Timeout)?;
        result.recv_timeout(wait).map_err(|_| SinkFlushError::Timeout)?
    }

    fn default_batcher_config(&self) -> rerun::log::ChunkBatcherConfig {
        // A live view wants data as it happens, as Rerun's own gRPC sink does.
        rerun::log::ChunkBatcherConfig::LOW_LATENCY
    }
}
