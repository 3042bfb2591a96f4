//! [`EngineConfig`] from a JSON file: a partial override of the defaults for experiments.
//!
//! Keys are checked against the defaults' own shape before the typed parse, so an unknown or
//! misspelt key is refused with its whole path (`adapt.selection.grow_fraction`), and the
//! values are then checked for range, each error naming its key.

use std::fmt::Display;
use std::path::Path;

use serde_json::Value;

use crate::engine::sa6d::EngineConfig;
use crate::error::{Error, Result};

impl EngineConfig {
    /// The defaults overridden by the JSON object in `path` (any subset of the keys).
    pub fn from_json_file(path: &Path) -> Result<EngineConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            Error::invalid(
                "engine_config",
                format!("cannot read {}: {e}", path.display()),
            )
        })?;
        Self::from_json_str(&text)
            .map_err(|e| Error::invalid("engine_config", format!("{}: {e}", path.display())))
    }

    /// The defaults overridden by a JSON object; see [`Self::from_json_file`].
    pub fn from_json_str(text: &str) -> Result<EngineConfig> {
        let given: Value = serde_json::from_str(text)
            .map_err(|e| Error::invalid("engine_config", format!("not JSON: {e}")))?;
        let defaults = serde_json::to_value(EngineConfig::default())
            .map_err(|e| Error::Internal(format!("engine defaults as JSON: {e}")))?;
        check_keys("", &given, &defaults)?;
        let config: EngineConfig = serde_json::from_str(text)
            .map_err(|e| Error::invalid("engine_config", e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    /// Refuses values outside their meaningful range, naming the key.
    pub fn validate(&self) -> Result<()> {
        let q = &self.query;
        if let Some(c) = q.min_confidence {
            real("query.min_confidence", c, -1.0, 1.0)?;
        }
        int("query.retrieval_hypotheses", q.retrieval_hypotheses, 1, 64)?;
        int("query.keypoint_references", q.keypoint_references, 0, 64)?;
        int("query.polish_top", q.polish_top, 0, 64)?;
        real("query.verify_margin", q.verify_margin, 0.0, 2.0)?;
        real(
            "query.min_found_confidence",
            q.min_found_confidence,
            0.0,
            1.0,
        )?;
        int(
            "query.verify_max_candidates",
            q.verify_max_candidates,
            1,
            16,
        )?;
        real(
            "query.verify_segment_weight",
            q.verify_segment_weight,
            0.0,
            10.0,
        )?;
        real(
            "query.retrieval_separation_deg",
            q.retrieval_separation_deg,
            0.0,
            180.0,
        )?;
        real(
            "query.retrieval_rescore_share",
            q.retrieval_rescore_share,
            0.0,
            1.0,
        )?;
        let i = &q.identify;
        real("query.identify.union_margin", i.union_margin, -1.0, 1.0)?;
        real(
            "query.identify.union_max_depth_rel",
            i.union_max_depth_rel,
            0.0,
            10.0,
        )?;
        int(
            "query.identify.union_max_segments",
            i.union_max_segments,
            1,
            64,
        )?;
        int("query.identify.union_starts", i.union_starts, 1, 64)?;
        real("query.identify.union_close", i.union_close, -1.0, 1.0)?;
        real("query.identify.size_pull", i.size_pull, 0.0, 10.0)?;

        let a = &self.adapt;
        int("adapt.hidden", a.hidden, 1, 4096)?;
        int("adapt.out_dim", a.out_dim, 1, 4096)?;
        real_open("adapt.tau", a.tau, 0.0, 10.0)?;
        real_open("adapt.learning_rate", a.learning_rate, 0.0, 10.0)?;
        real("adapt.stop_loss", a.stop_loss, 0.0, f32::MAX)?;
        int(
            "adapt.max_cells_per_segment",
            a.max_cells_per_segment,
            1,
            usize::MAX,
        )?;
        real("adapt.outlier_margin", a.outlier_margin, 0.0, 2.0)?;
        real("adapt.gap_outlier_mm", a.gap_outlier_mm, 0.0, f32::MAX)?;
        real("adapt.augment_occlusion", a.augment_occlusion, 0.0, 1.0)?;
        real("adapt.size_weight", a.size_weight, 0.0, f32::MAX)?;
        real("adapt.size_lo_slack", a.size_lo_slack, 0.0, f32::MAX)?;
        real("adapt.size_hi_slack", a.size_hi_slack, 0.0, f32::MAX)?;
        real("adapt.prototype_weight", a.prototype_weight, 0.0, 1.0)?;
        int("adapt.prototype_top_k", a.prototype_top_k, 1, usize::MAX)?;
        let s = &a.selection;
        real_open(
            "adapt.selection.depth_tolerance_m",
            s.depth_tolerance_m,
            0.0,
            1.0,
        )?;
        real_open("adapt.selection.match_radius_m", s.match_radius_m, 0.0, 1.0)?;
        real("adapt.selection.grow_fraction", s.grow_fraction, 0.0, 1.0)?;
        int("adapt.selection.sample_step_px", s.sample_step_px, 1, 64)?;
        real_open(
            "adapt.selection.search_extent",
            s.search_extent,
            0.0,
            f32::MAX,
        )?;
        real("adapt.selection.touch_fraction", s.touch_fraction, 0.0, 1.0)?;
        real_open("adapt.selection.ball_extent", s.ball_extent, 0.0, f32::MAX)?;
        real("adapt.selection.ball_share", s.ball_share, 0.0, 1.0)?;

        int("roll_steps", self.roll_steps, 1, 360)?;

        let g = &self.segment;
        int("segment.plane_iterations", g.plane_iterations, 1, 100_000)?;
        real(
            "segment.plane_min_dist_mm",
            g.plane_min_dist_mm,
            0.0,
            f32::MAX,
        )?;
        real("segment.plane_rel_dist", g.plane_rel_dist, 0.0, 1.0)?;
        real("segment.plane_min_share", g.plane_min_share, 0.0, 1.0)?;
        real(
            "segment.plane_behind_weight",
            g.plane_behind_weight,
            0.0,
            f32::MAX,
        )?;
        real_open("segment.depth_step_rel", g.depth_step_rel, 0.0, 1.0)?;
        real_open("segment.concavity", g.concavity, 0.0, f32::MAX)?;
        real(
            "segment.colour_edge_delta_e",
            g.colour_edge_delta_e,
            0.0,
            f32::MAX,
        )?;
        real("segment.appearance_factor", g.appearance_factor, 0.0, 1.0)?;
        real("segment.attach_drop_mm", g.attach_drop_mm, 0.0, f32::MAX)?;
        real("segment.attach_min_share", g.attach_min_share, 0.0, 1.0)?;
        real("segment.enclose_min_share", g.enclose_min_share, 0.0, 1.0)?;
        real(
            "segment.enclose_max_colour_de",
            g.enclose_max_colour_de,
            0.0,
            f32::MAX,
        )?;
        real(
            "segment.enclose_min_hollow",
            g.enclose_min_hollow,
            0.0,
            f32::MAX,
        )?;
        real("segment.band_reclaim_cos", g.band_reclaim_cos, 0.0, 1.0)?;
        Ok(())
    }
}

/// `key` names a value within `lo..=hi` (finite).
fn real(key: &str, v: f32, lo: f32, hi: f32) -> Result<()> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(Error::invalid(key, format!("{v} is outside {lo}..={hi}")))
    }
}

/// `key` names a value within `lo < v <= hi` (finite).
fn real_open(key: &str, v: f32, lo: f32, hi: f32) -> Result<()> {
    if v.is_finite() && v > lo && v <= hi {
        Ok(())
    } else {
        Err(Error::invalid(
            key,
            format!("{v} must be > {lo} and <= {hi}"),
        ))
    }
}

/// `key` names a count within `lo..=hi`.
fn int<T: PartialOrd + Display>(key: &str, v: T, lo: T, hi: T) -> Result<()> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(Error::invalid(key, format!("{v} is outside {lo}..={hi}")))
    }
}

/// Every key of `given` exists in `defaults` (recursively, objects only), and a value whose
/// default is a table, number, flag or name is one too; `null` defaults (unset options) take
/// anything the typed parse accepts.
fn check_keys(path: &str, given: &Value, defaults: &Value) -> Result<()> {
    let at = |key: &str| {
        if path.is_empty() {
            key.to_string()
        } else {
            format!("{path}.{key}")
        }
    };
    let shown = if path.is_empty() {
        "engine_config"
    } else {
        path
    };
    match (given, defaults) {
        (Value::Object(g), Value::Object(d)) => {
            for (k, v) in g {
                match d.get(k) {
                    Some(dv) => check_keys(&at(k), v, dv)?,
                    None => {
                        let known: Vec<&str> = d.keys().map(String::as_str).collect();
                        return Err(Error::invalid(
                            at(k),
                            format!("unknown key (known here: {})", known.join(", ")),
                        ));
                    }
                }
            }
            Ok(())
        }
        (_, Value::Null) | (Value::Null, _) => Ok(()),
        (Value::Number(_), Value::Number(_))
        | (Value::Bool(_), Value::Bool(_))
        | (Value::String(_), Value::String(_)) => Ok(()),
        (_, d) => Err(Error::invalid(
            shown,
            format!("expected {}, got {given}", kind(d)),
        )),
    }
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "true or false",
        Value::Number(_) => "a number",
        Value::String(_) => "a name",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object of settings",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_and_an_empty_file_is_the_defaults() {
        let json = serde_json::to_string_pretty(&EngineConfig::default()).unwrap();
        assert_eq!(
            EngineConfig::from_json_str(&json).unwrap(),
            EngineConfig::default()
        );
        assert_eq!(
            EngineConfig::from_json_str("{}").unwrap(),
            EngineConfig::default()
        );
    }

    #[test]
    fn a_partial_file_overrides_only_its_keys() {
        let c = EngineConfig::from_json_str(
            r#"{"query": {"ablation": "no-rfm", "identify": {"size_pull": 0.1}},
                "adapt": {"selection": {"grow_fraction": 0.4}},
                "segment": {"concavity": 0.2}, "roll_steps": 12}"#,
        )
        .unwrap();
        let d = EngineConfig::default();
        assert_eq!(c.query.ablation, crate::engine::Ablation::NoRfm);
        assert_eq!(c.query.identify.size_pull, 0.1);
        assert_eq!(c.adapt.selection.grow_fraction, 0.4);
        assert_eq!(c.segment.concavity, 0.2);
        assert_eq!(c.roll_steps, 12);
        assert_eq!(c.query.retrieval_hypotheses, d.query.retrieval_hypotheses);
        assert_eq!(c.adapt.tau, d.adapt.tau);
        assert_eq!(c.segment.depth_step_rel, d.segment.depth_step_rel);
    }

    #[test]
    fn unknown_keys_are_refused_with_their_path() {
        for (json, path) in [
            (r#"{"quer": {}}"#, "quer"),
            (
                r#"{"adapt": {"selection": {"grow_fractio": 0.4}}}"#,
                "adapt.selection.grow_fractio",
            ),
            (
                r#"{"query": {"identify": {"threshold": 0.4}}}"#,
                "query.identify.threshold",
            ),
        ] {
            let e = EngineConfig::from_json_str(json).unwrap_err().to_string();
            assert!(e.contains(path) && e.contains("unknown key"), "{json}: {e}");
        }
        let e = EngineConfig::from_json_str(r#"{"adapt": {"tau": "low"}}"#)
            .unwrap_err()
            .to_string();
        assert!(e.contains("adapt.tau") && e.contains("number"), "{e}");
    }

    #[test]
    fn values_out_of_range_are_refused_with_their_key() {
        for (json, key) in [
            (
                r#"{"query": {"min_confidence": 7}}"#,
                "query.min_confidence",
            ),
            (r#"{"adapt": {"tau": 0}}"#, "adapt.tau"),
            (
                r#"{"adapt": {"prototype_weight": 1.5}}"#,
                "adapt.prototype_weight",
            ),
            (
                r#"{"segment": {"attach_min_share": -0.1}}"#,
                "segment.attach_min_share",
            ),
            (r#"{"roll_steps": 0}"#, "roll_steps"),
        ] {
            let e = EngineConfig::from_json_str(json).unwrap_err().to_string();
            assert!(e.contains(key), "{json}: {e}");
        }
    }

    #[test]
    fn a_missing_file_names_its_path() {
        let e = EngineConfig::from_json_file(Path::new("/no/such/engine.json"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/no/such/engine.json"), "{e}");
    }
}
