//! Both PLY readers on arbitrary bytes: the mesh reader (`dataset::ply`) and the point-cloud
//! reader (`geometry::ply`). Any panic, hang or allocation sized by a header is a finding.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = sa6d::dataset::ply::parse_ply(data) {
        let n = m.vertices_mm.len();
        assert!(m.faces.iter().flatten().all(|&i| (i as usize) < n));
        assert!(m.colors.as_ref().is_none_or(|c| c.len() == n));
    }
    if let Ok(c) = sa6d::geometry::ply::read_ply_from(std::io::Cursor::new(data)) {
        let n = c.points.len();
        assert!(c.normals.as_ref().is_none_or(|v| v.len() == n));
        assert!(c.colors.as_ref().is_none_or(|v| v.len() == n));
    }
});
