//! The `prior` coarse localizer: the pose the recording itself offers — a revisit's odometry estimate
//! (`odometry.txt`), otherwise the frame's recorded pose. With a drifting odometry it measures what the
//! refinement alone recovers; with recorded poses it gives the refinement's error from the truth.

use dgsg_components::reloc::{CoarseLocalizer, CoarsePose, LocalizeError, LocalizeRequest};

pub struct PriorLocalizer;

impl CoarseLocalizer for PriorLocalizer {
    fn name(&self) -> &str {
        "prior"
    }

    fn localize(&mut self, request: &LocalizeRequest) -> Result<Option<CoarsePose>, LocalizeError> {
        let frame = request.frame;
        Ok(frame.odometry_world_from_camera.or(frame.world_from_camera).map(|world_from_camera| CoarsePose {
            world_from_camera,
            fitness: 1.0,
            views: Vec::new(),
            alternatives: Vec::new(),
        }))
    }
}
