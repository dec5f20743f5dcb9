//! Ingest: the next frame from the read-ahead feed into `CurrentFrame`.

use bevy_ecs::system::{Res, ResMut};
use dgsg_components::frame::FeedStatus;
use dgsg_components::{CurrentFrame, FeedItem, FrameFeed};

/// Reasons of skipped frames kept for the run summary; the count keeps going past this.
const KEPT_SKIP_REASONS: usize = 16;

/// Takes the next frame, counting (and warning about) frames the reader skipped. With no feed, or when
/// the feed is exhausted or failed, leaves `CurrentFrame` empty and marks the feed ended.
pub fn ingest_frame(feed: Option<Res<FrameFeed>>, mut current: ResMut<CurrentFrame>, mut status: ResMut<FeedStatus>) {
    current.frame = None;
    current.observations.clear();
    let Some(feed) = feed else {
        status.ended = true;
        return;
    };
    loop {
        match feed.receiver.recv() {
            Ok(FeedItem::Frame(frame)) => {
                status.frames += 1;
                current.frame = Some(*frame);
                return;
            }
            Ok(FeedItem::Skipped { index, reason }) => {
                tracing::warn!("skipped frame {index}: {reason}");
                status.skipped += 1;
                if status.skip_reasons.len() < KEPT_SKIP_REASONS {
                    status.skip_reasons.push(format!("frame {index}: {reason}"));
                }
            }
            Ok(FeedItem::Failed(message)) => {
                status.error = Some(message);
                status.ended = true;
                return;
            }
            Err(_) => {
                status.ended = true;
                return;
            }
        }
    }
}
