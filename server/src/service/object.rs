//! What the API says about objects, and the checks of what clients send about them.

use crate::engine::contract::RegisterReport;
use crate::error::{Error, Result};
use crate::store::{Labels, ObjectMeta};

/// Longest object id accepted.
pub const MAX_OBJECT_ID_LEN: usize = 64;
/// Longest display name accepted, characters.
pub const MAX_DISPLAY_NAME_LEN: usize = 256;
/// Labels one object may carry.
pub const MAX_LABELS: usize = 64;
/// Longest label key, characters.
pub const MAX_LABEL_KEY_LEN: usize = 63;
/// Longest label value, characters.
pub const MAX_LABEL_VALUE_LEN: usize = 256;
/// Objects per page when the request does not say.
pub const DEFAULT_PAGE_SIZE: usize = 100;
/// Objects per page at most; larger requests get this many.
pub const MAX_PAGE_SIZE: usize = 1000;

/// Lifecycle of an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectState {
    /// Collecting references; not usable for estimates yet.
    Collecting,
    /// Has a model this server can use.
    Registered,
}

/// What the API reports about an object.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectInfo {
    /// Identity, name and labels.
    pub meta: ObjectMeta,
    /// Lifecycle state.
    pub state: ObjectState,
    /// References stored for it.
    pub reference_count: usize,
    /// Set once registered.
    pub report: Option<RegisterReport>,
    /// Size of the stored model, bytes (0 before registration).
    pub model_size_bytes: usize,
    /// Counts registrations from 1; 0 before the first. Estimates use the newest.
    pub model_version: u64,
}

/// A change of an object's description; `None` leaves a field as it is.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ObjectUpdate {
    /// New display name.
    pub display_name: Option<String>,
    /// New labels, replacing all the old ones.
    pub labels: Option<Labels>,
}

/// One page request of `ListObjects`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ListQuery {
    /// Objects per page; 0 means [`DEFAULT_PAGE_SIZE`], more than [`MAX_PAGE_SIZE`] means that.
    pub page_size: usize,
    /// `next_page_token` of the previous page; empty for the first.
    pub page_token: String,
    /// Only objects in this state.
    pub state: Option<ObjectState>,
}

/// One page of objects, ordered by id.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectPage {
    /// The objects.
    pub objects: Vec<ObjectInfo>,
    /// Pass as `page_token` for the next page; empty on the last page.
    pub next_page_token: String,
}

/// Checks an object id: 1–64 characters from `[A-Za-z0-9_-]` (it names a file on disk).
pub fn validate_object_id(field: &str, id: &str) -> Result<()> {
    if id.is_empty() || id.len() > MAX_OBJECT_ID_LEN {
        return Err(Error::invalid(
            field,
            format!("must be 1–{MAX_OBJECT_ID_LEN} characters, got {}", id.len()),
        ));
    }
    if let Some(c) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        return Err(Error::invalid(
            field,
            format!("character {c:?} not allowed (use A-Z a-z 0-9 _ -)"),
        ));
    }
    Ok(())
}

/// Checks a display name: at most 256 characters, no control characters.
pub fn validate_display_name(field: &str, name: &str) -> Result<()> {
    let n = name.chars().count();
    if n > MAX_DISPLAY_NAME_LEN {
        return Err(Error::invalid(
            field,
            format!("{n} characters, limit {MAX_DISPLAY_NAME_LEN}"),
        ));
    }
    if name.chars().any(char::is_control) {
        return Err(Error::invalid(field, "control characters are not allowed"));
    }
    Ok(())
}

/// Checks labels: at most 64; keys 1–63 characters from `[A-Za-z0-9_.-/]` starting with a
/// letter or digit; values at most 256 characters without control characters.
pub fn validate_labels(field: &str, labels: &Labels) -> Result<()> {
    if labels.len() > MAX_LABELS {
        return Err(Error::invalid(
            field,
            format!("{} labels, limit {MAX_LABELS}", labels.len()),
        ));
    }
    for (key, value) in labels {
        let at = format!("{field}[{key:?}]");
        let n = key.chars().count();
        if n == 0 || n > MAX_LABEL_KEY_LEN {
            return Err(Error::invalid(
                &at,
                format!("key must be 1–{MAX_LABEL_KEY_LEN} characters, got {n}"),
            ));
        }
        if !key.starts_with(|c: char| c.is_ascii_alphanumeric())
            || !key
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "_.-/".contains(c))
        {
            return Err(Error::invalid(
                &at,
                "key must start with a letter or digit and use A-Z a-z 0-9 _ . - /",
            ));
        }
        let n = value.chars().count();
        if n > MAX_LABEL_VALUE_LEN {
            return Err(Error::invalid(
                &at,
                format!("value has {n} characters, limit {MAX_LABEL_VALUE_LEN}"),
            ));
        }
        if value.chars().any(char::is_control) {
            return Err(Error::invalid(&at, "control characters are not allowed"));
        }
    }
    Ok(())
}

/// Prefix of page tokens, so that a token of another kind or version is told apart.
const TOKEN_PREFIX: &str = "o1.";

/// The token that resumes a listing after `last_id`.
pub fn page_token_after(last_id: &str) -> String {
    let hex: String = last_id.bytes().map(|b| format!("{b:02x}")).collect();
    format!("{TOKEN_PREFIX}{hex}")
}

/// The object id a page token resumes after; `InvalidInput` (field `page_token`) for anything
/// that is not a token this service gave out.
pub fn parse_page_token(token: &str) -> Result<Option<String>> {
    if token.is_empty() {
        return Ok(None);
    }
    let bad = || Error::invalid("page_token", "not a next_page_token of a previous page");
    let hex = token.strip_prefix(TOKEN_PREFIX).ok_or_else(bad)?;
    if hex.len() % 2 != 0 || hex.len() > 2 * MAX_OBJECT_ID_LEN {
        return Err(bad());
    }
    let bytes = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16))
        .collect::<std::result::Result<Vec<u8>, _>>()
        .map_err(|_| bad())?;
    let id = String::from_utf8(bytes).map_err(|_| bad())?;
    validate_object_id("page_token", &id).map_err(|_| bad())?;
    Ok(Some(id))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_tokens_round_trip_and_refuse_strangers() {
        let t = page_token_after("mug-2_x");
        assert_eq!(parse_page_token(&t).unwrap().as_deref(), Some("mug-2_x"));
        assert_eq!(parse_page_token("").unwrap(), None);
        for bad in ["mug", "o1.zz", "o1.2", "o1.2f2e", "x1.6d"] {
            let e = parse_page_token(bad).unwrap_err().to_string();
            assert!(e.contains("page_token"), "{bad}: {e}");
        }
    }

    #[test]
    fn labels_are_checked_by_key() {
        let ok = Labels::from([("sku".into(), "A-1".into()), ("bin/row".into(), "3".into())]);
        validate_labels("labels", &ok).unwrap();
        let e = validate_labels("labels", &Labels::from([("-x".into(), "1".into())]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("labels[\"-x\"]"), "{e}");
        let long = Labels::from([("k".into(), "v".repeat(300))]);
        assert!(validate_labels("labels", &long).is_err());
        let many: Labels = (0..65).map(|i| (format!("k{i}"), String::new())).collect();
        assert!(validate_labels("labels", &many).is_err());
    }
}
