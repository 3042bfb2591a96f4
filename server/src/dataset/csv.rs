//! BOP result CSV: `scene_id,im_id,obj_id,score,R,t,time`, R as 9 space-separated row-major
//! values, t in mm (space-separated), time in seconds (-1 when unknown).

use std::io::Write;
use std::path::Path;

use crate::dataset::json::{pose_from_json, rotation_to_row_major};
use crate::error::{Error, Result};
use crate::math::Iso3;

/// The header line BOP's toolkit writes and expects.
pub const HEADER: &str = "scene_id,im_id,obj_id,score,R,t,time";

/// One pose estimate as stored in a result CSV.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEstimate {
    /// Scene id.
    pub scene_id: u32,
    /// Image id.
    pub im_id: u32,
    /// Model id.
    pub obj_id: u32,
    /// Confidence; higher is better.
    pub score: f64,
    /// Estimated model-to-camera pose, translation in mm.
    pub camera_from_object: Iso3,
    /// Time spent on the image, seconds (BOP: the same for every estimate of one image), -1 unknown.
    pub time_s: f64,
}

/// Reads a result CSV (header optional), naming the line and column of any bad value.
pub fn read_results(path: &Path) -> Result<Vec<PoseEstimate>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::NotFound(format!("{}: {e}", path.display())))?;
    parse_results(&text).map_err(|e| match e {
        Error::InvalidInput { field, reason } => Error::InvalidInput {
            field: format!("{}:{field}", path.display()),
            reason,
        },
        other => other,
    })
}

/// Parses result CSV text.
pub fn parse_results(text: &str) -> Result<Vec<PoseEstimate>> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        let lineno = n + 1;
        if line.is_empty() || (n == 0 && line.starts_with("scene_id")) {
            continue;
        }
        let cols: Vec<&str> = line.split(',').collect();
        if cols.len() != 7 {
            return Err(Error::invalid(
                format!("line {lineno}"),
                format!("{} columns, expected 7 ({HEADER})", cols.len()),
            ));
        }
        let field = |c: &str| format!("line {lineno}.{c}");
        let int = |i: usize, c: &str| -> Result<u32> {
            cols[i]
                .trim()
                .parse()
                .map_err(|_| Error::invalid(field(c), format!("not an id: {:?}", cols[i])))
        };
        let num = |i: usize, c: &str| -> Result<f64> {
            let v: f64 = cols[i]
                .trim()
                .parse()
                .map_err(|_| Error::invalid(field(c), format!("not a number: {:?}", cols[i])))?;
            if v.is_nan() {
                return Err(Error::invalid(field(c), "NaN"));
            }
            Ok(v)
        };
        let floats = |i: usize, c: &str| -> Result<Vec<f64>> {
            cols[i]
                .split_whitespace()
                .map(|s| {
                    s.parse::<f64>()
                        .map_err(|_| Error::invalid(field(c), format!("not a number: {s:?}")))
                })
                .collect()
        };
        out.push(PoseEstimate {
            scene_id: int(0, "scene_id")?,
            im_id: int(1, "im_id")?,
            obj_id: int(2, "obj_id")?,
            score: num(3, "score")?,
            camera_from_object: pose_from_json(
                &floats(4, "R")?,
                &floats(5, "t")?,
                &field("R"),
                &field("t"),
            )?,
            time_s: num(6, "time")?,
        });
    }
    Ok(out)
}

/// Formats estimates as result CSV text (with header).
pub fn format_results(estimates: &[PoseEstimate]) -> String {
    let mut s = String::with_capacity(64 + estimates.len() * 200);
    s.push_str(HEADER);
    s.push('\n');
    for e in estimates {
        let r = rotation_to_row_major(&e.camera_from_object);
        let t = e.camera_from_object.translation.vector;
        let r: Vec<String> = r.iter().map(|v| format!("{v:.8}")).collect();
        s.push_str(&format!(
            "{},{},{},{},{},{:.4} {:.4} {:.4},{}\n",
            e.scene_id,
            e.im_id,
            e.obj_id,
            e.score,
            r.join(" "),
            t.x,
            t.y,
            t.z,
            e.time_s
        ));
    }
    s
}

/// Writes a result CSV.
pub fn write_results(path: &Path, estimates: &[PoseEstimate]) -> Result<()> {
    let mut f = std::fs::File::create(path)?;
    f.write_all(format_results(estimates).as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Vec3;

    #[test]
    fn round_trip() {
        let pose = Iso3::new(Vec3::new(12.5, -3.0, 640.25), Vec3::new(0.3, -1.1, 2.0));
        let e = PoseEstimate {
            scene_id: 3,
            im_id: 17,
            obj_id: 5,
            score: 0.75,
            camera_from_object: pose,
            time_s: 0.125,
        };
        let back = parse_results(&format_results(std::slice::from_ref(&e))).unwrap();
        assert_eq!(back.len(), 1);
        let b = &back[0];
        assert_eq!(
            (b.scene_id, b.im_id, b.obj_id, b.score, b.time_s),
            (3, 17, 5, 0.75, 0.125)
        );
        assert!((b.camera_from_object.translation.vector - pose.translation.vector).norm() < 1e-3);
        assert!(b.camera_from_object.rotation.angle_to(&pose.rotation) < 1e-5);
    }

    #[test]
    fn bad_lines_name_line_and_column() {
        let e =
            parse_results("scene_id,im_id,obj_id,score,R,t,time\n1,2,3,0.5,1 0 0 0 1 0,0 0 1,-1\n")
                .unwrap_err();
        assert!(e.to_string().contains("line 2.R: 6 values"), "{e}");
        let e = parse_results("1,2,3,0.5\n").unwrap_err();
        assert!(e.to_string().contains("columns"), "{e}");
        let e = parse_results("1,2,3,0.5,2 0 0 0 1 0 0 0 1,0 0 100,-1\n").unwrap_err();
        assert!(e.to_string().contains("line 1.R"), "{e}");
        let e = parse_results("1,x,3,0.5,1 0 0 0 1 0 0 0 1,0 0 100,-1\n").unwrap_err();
        assert!(e.to_string().contains("line 1.im_id"), "{e}");
    }
}
