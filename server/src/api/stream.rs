//! What one estimate stream remembers between frames, shared by gRPC `EstimateStream` and the
//! HTTP NDJSON stream so both edges follow an object the same way: an empty `object_ids` repeats
//! the previous frame's, and each object's last found pose is the next frame's prior (checked by
//! the engine, not trusted); an explicit prior in the request wins. Every answer after an
//! object's first says how it was reached: tracked, re-detected or lost.

use std::collections::{HashMap, HashSet};
use std::time::Instant;

use sa6d_proto::v1 as pb;

use super::convert;
use crate::engine::contract::{PoseEngine, Presence};
use crate::error::Result;
use crate::math::Iso3;
use crate::service::Service;

/// The state of one stream.
#[derive(Debug, Default)]
pub struct StreamState {
    ids: Vec<String>,
    poses: HashMap<String, Iso3>,
    /// Objects answered on an earlier frame: without a pose to follow now, they were lost.
    answered: HashSet<String>,
    next_frame: u64,
}

impl StreamState {
    /// A stream before its first frame.
    pub fn new() -> Self {
        Self::default()
    }

    /// Answers the next frame and remembers its poses. Dropping the future cancels the engine
    /// work (the service's guard sets the cancel flag).
    pub async fn step<E: PoseEngine>(
        &mut self,
        service: &Service<E>,
        request: pb::EstimateRequest,
    ) -> Result<pb::EstimateResponse> {
        let started = Instant::now();
        let frame_index = self.next_frame;
        self.next_frame += 1;
        let input = convert::estimate_request(request, &self.ids, &self.poses)?;
        self.ids = input.object_ids.clone();
        let ids = &self.ids;
        self.poses.retain(|id, _| ids.contains(id));
        let deadline = service.limits().request_timeout;
        let out = service
            .estimate(input.object_ids, input.frame, input.options, deadline)
            .await?;
        let mut out = out;
        for a in &mut out {
            // An object this stream followed before and holds no pose for now was lost: the
            // full pipeline's answer is a re-detection, or the object is still lost.
            let before = !self.answered.insert(a.object_id.clone());
            a.estimate.track = a.estimate.track.in_stream(a.estimate.status, before);
            match (a.estimate.status, a.estimate.camera_from_object) {
                (Presence::Found, Some(p)) => {
                    self.poses.insert(a.object_id.clone(), p);
                }
                _ => {
                    self.poses.remove(&a.object_id);
                }
            }
        }
        Ok(pb::EstimateResponse {
            estimates: out.iter().map(convert::answer_to_pb).collect(),
            total_ms: started.elapsed().as_secs_f64() * 1000.0,
            frame_index,
        })
    }
}
