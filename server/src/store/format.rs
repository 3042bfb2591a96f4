//! The on-disk layout of one object file: a fixed header, then a postcard payload.
//!
//! ```text
//! offset  size  field
//!      0     8  magic  b"SA6DOBJ\0"
//!      8     4  format version (u32 LE) — of the payload: 3; still read are 2 (no symmetry
//!               in the report) and 1 (nor labels, nor model versions)
//!     12     4  engine model version (u32 LE) — `PoseEngine::model_version` of the model inside
//!     16     8  payload length in bytes (u64 LE)
//!     24     4  CRC-32 (IEEE) of the payload (u32 LE)
//!     28     …  payload: postcard(`StoredObject`)
//! ```

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::engine::contract::RegisterReport;
use crate::math::{Intrinsics, Iso3, Real};

/// First bytes of every object file.
pub const MAGIC: &[u8; 8] = b"SA6DOBJ\0";
/// Version of the payload this build writes.
pub const FORMAT_VERSION: u32 = 3;
/// The oldest payload version this build still reads.
const OLDEST_READ_VERSION: u32 = 1;

/// Free-form key/value tags of an object (SKU, bin, customer), ordered by key.
pub type Labels = BTreeMap<String, String>;
/// Bytes before the payload.
pub const HEADER_LEN: usize = 28;

/// Identity and bookkeeping of an object.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObjectMeta {
    /// Validated id (also the file stem).
    pub object_id: String,
    /// Free text from the client.
    pub display_name: String,
    /// Tags set on create and by updates.
    pub labels: Labels,
    /// Creation time, ms since the Unix epoch.
    pub created_unix_ms: u64,
}

/// One reference as persisted: the compressed images the client sent (or PNG-encoded raw
/// pixels), so that a stored object can be registered again from exactly the same input.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceRecord {
    /// PNG or JPEG bytes of the colour image.
    #[serde(with = "byte_buf")]
    pub rgb_encoded: Vec<u8>,
    /// 16-bit greyscale PNG of raw depth values.
    #[serde(with = "byte_buf")]
    pub depth_png16: Vec<u8>,
    /// Millimetres per raw depth unit.
    pub depth_scale_mm: f64,
    /// Intrinsics of the frame.
    pub intrinsics: Intrinsics,
    /// Rotation of `camera_from_object` as a unit quaternion (i, j, k, w).
    pub rotation_ijkw: [Real; 4],
    /// Translation of `camera_from_object`, mm.
    pub translation_mm: [Real; 3],
}

impl ReferenceRecord {
    /// The stored pose as a transform.
    pub fn camera_from_object(&self) -> Iso3 {
        let [i, j, k, w] = self.rotation_ijkw;
        let q = nalgebra::UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(w, i, j, k));
        let [x, y, z] = self.translation_mm;
        Iso3::from_parts(nalgebra::Translation3::new(x, y, z), q)
    }

    /// Splits a transform into the stored fields.
    pub fn pose_fields(camera_from_object: &Iso3) -> ([Real; 4], [Real; 3]) {
        let q = camera_from_object.rotation.quaternion();
        let t = camera_from_object.translation.vector;
        ([q.i, q.j, q.k, q.w], [t.x, t.y, t.z])
    }
}

/// A registration result: the report and the engine's serialized model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Registration {
    /// Counts registrations of this object from 1; a new one replaces the model atomically.
    pub model_version: u64,
    /// What registration reported.
    pub report: RegisterReport,
    /// postcard(`PoseEngine::Model`), written under the header's engine model version.
    #[serde(with = "byte_buf")]
    pub model: Vec<u8>,
}

/// Everything stored about one object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredObject {
    /// Identity.
    pub meta: ObjectMeta,
    /// References in the order they were added.
    pub references: Vec<ReferenceRecord>,
    /// Present once registered.
    pub registration: Option<Registration>,
}

/// Payload version 2: the same object with a report that has no symmetry.
mod v2 {
    use serde::{Deserialize, Serialize};

    use super::ReferenceRecord;
    use crate::engine::contract::{SymmetryKind, SymmetryReport};

    #[derive(Clone, Copy, Serialize, Deserialize)]
    pub struct RegisterReport {
        pub loss: f32,
        pub iterations: u32,
        pub canonical_points: u32,
        pub diameter_mm: f32,
        pub time_ms: f64,
    }

    impl From<RegisterReport> for super::RegisterReport {
        fn from(r: RegisterReport) -> Self {
            Self {
                loss: r.loss,
                iterations: r.iterations,
                canonical_points: r.canonical_points,
                diameter_mm: r.diameter_mm,
                time_ms: r.time_ms,
                symmetry: SymmetryReport {
                    kind: SymmetryKind::Unknown,
                    ..SymmetryReport::default()
                },
            }
        }
    }

    #[derive(Deserialize)]
    pub struct Registration {
        pub model_version: u64,
        pub report: RegisterReport,
        #[serde(with = "super::byte_buf")]
        pub model: Vec<u8>,
    }

    #[derive(Deserialize)]
    pub struct StoredObject {
        pub meta: super::ObjectMeta,
        pub references: Vec<ReferenceRecord>,
        pub registration: Option<Registration>,
    }

    impl From<StoredObject> for super::StoredObject {
        fn from(o: StoredObject) -> Self {
            Self {
                meta: o.meta,
                references: o.references,
                registration: o.registration.map(|r| super::Registration {
                    model_version: r.model_version,
                    report: r.report.into(),
                    model: r.model,
                }),
            }
        }
    }
}

/// Payload version 1: the version-2 object without labels and model versions.
mod v1 {
    use serde::Deserialize;

    use super::v2::RegisterReport;
    use super::ReferenceRecord;

    #[derive(Deserialize)]
    pub struct ObjectMeta {
        pub object_id: String,
        pub display_name: String,
        pub created_unix_ms: u64,
    }

    #[derive(Deserialize)]
    pub struct Registration {
        pub report: RegisterReport,
        #[serde(with = "super::byte_buf")]
        pub model: Vec<u8>,
    }

    #[derive(Deserialize)]
    pub struct StoredObject {
        pub meta: ObjectMeta,
        pub references: Vec<ReferenceRecord>,
        pub registration: Option<Registration>,
    }

    impl From<StoredObject> for super::StoredObject {
        fn from(o: StoredObject) -> Self {
            Self {
                meta: super::ObjectMeta {
                    object_id: o.meta.object_id,
                    display_name: o.meta.display_name,
                    labels: super::Labels::new(),
                    created_unix_ms: o.meta.created_unix_ms,
                },
                references: o.references,
                registration: o.registration.map(|r| super::Registration {
                    model_version: 1,
                    report: r.report.into(),
                    model: r.model,
                }),
            }
        }
    }
}

/// Byte fields as one serde byte string instead of a sequence of `u8`: postcard writes both as
/// a varint length and the raw bytes (the files are the same), but reads a byte string with one
/// copy instead of one call per byte, which is what makes start-up with many objects fast.
pub(crate) mod byte_buf {
    use serde::de::{Error, SeqAccess, Visitor};
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct Bytes;
        impl<'de> Visitor<'de> for Bytes {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a byte string")
            }
            fn visit_bytes<E: Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E: Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<u8>, A::Error> {
                let mut out = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 20));
                while let Some(b) = seq.next_element()? {
                    out.push(b);
                }
                Ok(out)
            }
        }
        d.deserialize_byte_buf(Bytes)
    }
}

/// Why a file could not be read back; each names what was wrong, for the warning log.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Shorter than a header or than the header says.
    #[error("truncated: {0}")]
    Truncated(String),
    /// Not an object file.
    #[error("bad magic bytes")]
    BadMagic,
    /// Written by another layout version.
    #[error("format version {found}, this build reads {OLDEST_READ_VERSION}–{FORMAT_VERSION}")]
    UnsupportedVersion {
        /// Version in the file.
        found: u32,
    },
    /// The payload does not match its checksum.
    #[error("checksum mismatch (stored {stored:08x}, computed {computed:08x})")]
    Checksum {
        /// CRC in the header.
        stored: u32,
        /// CRC of the bytes read.
        computed: u32,
    },
    /// The payload passed the checksum but does not decode (a bug, or a foreign writer).
    #[error("payload does not decode: {0}")]
    Payload(String),
}

/// A reference as stored in one database row (postcard of the record).
pub fn encode_reference_row(record: &ReferenceRecord) -> Vec<u8> {
    postcard::to_stdvec(record).expect("postcard encodes plain data")
}

/// Reads a reference row back; anything else is a `Payload` error.
pub fn decode_reference_row(bytes: &[u8]) -> Result<ReferenceRecord, DecodeError> {
    postcard::from_bytes(bytes).map_err(|e| DecodeError::Payload(e.to_string()))
}

/// Serializes an object into the full file contents.
pub fn encode(object: &StoredObject, engine_model_version: u32) -> Vec<u8> {
    // postcard into a Vec cannot fail for these plain types.
    let payload = postcard::to_stdvec(object).expect("postcard encodes plain data");
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(&engine_model_version.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

/// Parses and verifies file contents; returns the object and the engine model version.
pub fn decode(bytes: &[u8]) -> Result<(StoredObject, u32), DecodeError> {
    if bytes.len() < HEADER_LEN {
        return Err(DecodeError::Truncated(format!(
            "{} bytes, header needs {HEADER_LEN}",
            bytes.len()
        )));
    }
    if &bytes[0..8] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
    let version = u32_at(8);
    if !(OLDEST_READ_VERSION..=FORMAT_VERSION).contains(&version) {
        return Err(DecodeError::UnsupportedVersion { found: version });
    }
    let engine_model_version = u32_at(12);
    let len = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes"));
    let stored = u32_at(24);
    let payload = &bytes[HEADER_LEN..];
    if payload.len() as u64 != len {
        return Err(DecodeError::Truncated(format!(
            "payload has {} bytes, header says {len}",
            payload.len()
        )));
    }
    let computed = crc32fast::hash(payload);
    if computed != stored {
        return Err(DecodeError::Checksum { stored, computed });
    }
    let payload_error = |e: postcard::Error| DecodeError::Payload(e.to_string());
    let object = match version {
        1 => postcard::from_bytes::<v1::StoredObject>(payload)
            .map_err(payload_error)?
            .into(),
        2 => postcard::from_bytes::<v2::StoredObject>(payload)
            .map_err(payload_error)?
            .into(),
        _ => postcard::from_bytes(payload).map_err(payload_error)?,
    };
    Ok((object, engine_model_version))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::contract::{SymmetryKind, SymmetryReport};

    fn sample() -> StoredObject {
        let pose = Iso3::translation(1.0, 2.0, 300.0);
        let (rotation_ijkw, translation_mm) = ReferenceRecord::pose_fields(&pose);
        StoredObject {
            meta: ObjectMeta {
                object_id: "mug".into(),
                display_name: "a mug".into(),
                labels: Labels::from([("sku".into(), "M-1".into())]),
                created_unix_ms: 42,
            },
            references: vec![ReferenceRecord {
                rgb_encoded: vec![1, 2, 3],
                depth_png16: vec![4, 5],
                depth_scale_mm: 0.1,
                intrinsics: Intrinsics {
                    fx: 500.0,
                    fy: 500.0,
                    cx: 320.0,
                    cy: 240.0,
                },
                rotation_ijkw,
                translation_mm,
            }],
            registration: Some(Registration {
                model_version: 3,
                report: RegisterReport {
                    loss: 0.005,
                    iterations: 12,
                    canonical_points: 1000,
                    diameter_mm: 120.0,
                    time_ms: 900.0,
                    symmetry: SymmetryReport {
                        kind: SymmetryKind::TextureFixed,
                        axis_in_object: [0.0, 0.0, 1.0],
                        axis_point_mm: [2.0, -1.0, 35.0],
                    },
                },
                model: vec![9; 10],
            }),
        }
    }

    #[test]
    fn round_trips() {
        let obj = sample();
        let bytes = encode(&obj, 7);
        assert_eq!(bytes[8..12], 3u32.to_le_bytes());
        let (back, v) = decode(&bytes).unwrap();
        assert_eq!(back, obj);
        assert_eq!(v, 7);
        assert_eq!(
            back.registration.unwrap().report.symmetry,
            obj.registration.unwrap().report.symmetry
        );
        assert_eq!(
            back.references[0].camera_from_object(),
            Iso3::translation(1.0, 2.0, 300.0)
        );
    }

    /// The layout before byte fields were byte strings: plain `Vec<u8>` sequences.
    #[derive(Serialize)]
    struct SeqBytes {
        rgb_encoded: Vec<u8>,
        depth_png16: Vec<u8>,
    }

    #[derive(Serialize)]
    struct StrBytes<'a> {
        #[serde(with = "byte_buf")]
        rgb_encoded: &'a Vec<u8>,
        #[serde(with = "byte_buf")]
        depth_png16: &'a Vec<u8>,
    }

    #[test]
    fn byte_fields_keep_the_file_layout() {
        let (rgb, depth) = ((0..=255u8).collect::<Vec<u8>>(), vec![7u8; 300]);
        let seq = postcard::to_allocvec(&SeqBytes {
            rgb_encoded: rgb.clone(),
            depth_png16: depth.clone(),
        })
        .unwrap();
        let strs = postcard::to_allocvec(&StrBytes {
            rgb_encoded: &rgb,
            depth_png16: &depth,
        })
        .unwrap();
        assert_eq!(seq, strs, "files written before and after read the same");
        let whole = encode(&sample(), 3);
        assert_eq!(decode(&whole).unwrap().0, sample());
    }

    #[derive(Serialize)]
    struct V1Meta<'a> {
        object_id: &'a str,
        display_name: &'a str,
        created_unix_ms: u64,
    }

    /// The report as versions 1 and 2 wrote it.
    fn old_report(r: &RegisterReport) -> v2::RegisterReport {
        v2::RegisterReport {
            loss: r.loss,
            iterations: r.iterations,
            canonical_points: r.canonical_points,
            diameter_mm: r.diameter_mm,
            time_ms: r.time_ms,
        }
    }

    /// A file of payload `version` around `payload`, otherwise as `encode` writes it.
    fn file_of(version: u32, payload: &[u8], engine_model_version: u32) -> Vec<u8> {
        let mut file = encode(&sample(), engine_model_version)[..HEADER_LEN].to_vec();
        file[8..12].copy_from_slice(&version.to_le_bytes());
        file[16..24].copy_from_slice(&(payload.len() as u64).to_le_bytes());
        file[24..28].copy_from_slice(&crc32fast::hash(payload).to_le_bytes());
        file.extend_from_slice(payload);
        file
    }

    #[derive(Serialize)]
    struct V2Registration<'a> {
        model_version: u64,
        report: v2::RegisterReport,
        #[serde(with = "byte_buf")]
        model: &'a Vec<u8>,
    }

    #[derive(Serialize)]
    struct V2Object<'a> {
        meta: &'a ObjectMeta,
        references: &'a [ReferenceRecord],
        registration: Option<V2Registration<'a>>,
    }

    #[test]
    fn version_2_files_still_read_with_unknown_symmetry() {
        let now = sample();
        let reg = now.registration.as_ref().unwrap();
        let payload = postcard::to_stdvec(&V2Object {
            meta: &now.meta,
            references: &now.references,
            registration: Some(V2Registration {
                model_version: reg.model_version,
                report: old_report(&reg.report),
                model: &reg.model,
            }),
        })
        .unwrap();
        let (old, v) = decode(&file_of(2, &payload, 6)).unwrap();
        assert_eq!(v, 6);
        let old_reg = old.registration.as_ref().unwrap();
        assert_eq!(old_reg.report.symmetry.kind, SymmetryKind::Unknown);
        assert_eq!(old_reg.report.symmetry, SymmetryReport::default());
        let expected = StoredObject {
            registration: Some(Registration {
                report: RegisterReport {
                    symmetry: SymmetryReport::default(),
                    ..reg.report
                },
                ..reg.clone()
            }),
            ..now.clone()
        };
        assert_eq!(old, expected);
        assert!(
            decode(&file_of(3, &payload, 6)).is_err(),
            "a version-2 payload is not a version-3 one"
        );
    }

    #[derive(Serialize)]
    struct V1Registration<'a> {
        report: v2::RegisterReport,
        #[serde(with = "byte_buf")]
        model: &'a Vec<u8>,
    }

    #[derive(Serialize)]
    struct V1Object<'a> {
        meta: V1Meta<'a>,
        references: &'a [ReferenceRecord],
        registration: Option<V1Registration<'a>>,
    }

    #[test]
    fn version_1_files_still_read() {
        let now = sample();
        let reg = now.registration.as_ref().unwrap();
        let payload = postcard::to_stdvec(&V1Object {
            meta: V1Meta {
                object_id: &now.meta.object_id,
                display_name: &now.meta.display_name,
                created_unix_ms: now.meta.created_unix_ms,
            },
            references: &now.references,
            registration: Some(V1Registration {
                report: old_report(&reg.report),
                model: &reg.model,
            }),
        })
        .unwrap();
        let (old, v) = decode(&file_of(1, &payload, 5)).unwrap();
        assert_eq!(v, 5);
        assert!(old.meta.labels.is_empty());
        assert_eq!(old.registration.as_ref().unwrap().model_version, 1);
        assert_eq!(old.references, now.references);
        let old_reg = old.registration.unwrap();
        assert_eq!(old_reg.model, reg.model);
        assert_eq!(old_reg.report.diameter_mm, reg.report.diameter_mm);
        assert_eq!(old_reg.report.symmetry.kind, SymmetryKind::Unknown);
    }

    #[test]
    fn every_damage_is_detected() {
        let bytes = encode(&sample(), 1);
        assert!(matches!(
            decode(&bytes[..10]),
            Err(DecodeError::Truncated(_))
        ));
        assert!(matches!(
            decode(&bytes[..bytes.len() - 1]),
            Err(DecodeError::Truncated(_))
        ));
        let mut flipped = bytes.clone();
        let last = flipped.len() - 3;
        flipped[last] ^= 0x40;
        assert!(matches!(
            decode(&flipped),
            Err(DecodeError::Checksum { .. })
        ));
        let mut magic = bytes.clone();
        magic[0] = b'X';
        assert_eq!(decode(&magic), Err(DecodeError::BadMagic));
        let mut version = bytes;
        version[8] = 99;
        assert_eq!(
            decode(&version),
            Err(DecodeError::UnsupportedVersion { found: 99 })
        );
    }
}
