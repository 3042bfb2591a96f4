//! Wire messages from a generated BOP dataset (`sa6d synth` layout): the reference frames of its
//! first target and its test frames, with the files' bytes as they are.

use std::path::Path;

use sa6d::dataset::{Dataset, Scene};
use sa6d_cli::wire;
use sa6d_client::pb;

/// A dataset image as a wire frame.
pub fn frame_of(scene: &Scene, im_id: u32) -> pb::Frame {
    let cam = scene.camera(im_id).expect("camera");
    wire::frame_from_files(
        &scene.dir.join(format!("rgb/{im_id:06}.png")),
        &scene.dir.join(format!("depth/{im_id:06}.png")),
        cam.depth_scale_mm,
        &cam.intrinsics,
    )
    .expect("frame files")
}

/// Object 1's reference frames (split `ref`, scene 1) with their poses.
pub fn references(root: &Path) -> Vec<pb::ReferenceFrame> {
    let ds = Dataset::open(root).expect("dataset");
    let scene = ds.scene("ref", 1).expect("ref scene");
    scene
        .image_ids()
        .into_iter()
        .map(|im| {
            let gt = scene
                .gt_of(im)
                .iter()
                .find(|g| g.obj_id == 1)
                .expect("target annotated");
            pb::ReferenceFrame {
                frame: Some(frame_of(&scene, im)),
                camera_from_object: Some(wire::pose(&gt.camera_from_object)),
            }
        })
        .collect()
}
