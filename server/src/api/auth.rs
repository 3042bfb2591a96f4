//! Bearer API keys, compared in constant time; shared by both edges.

use std::sync::Arc;

use subtle::{Choice, ConstantTimeEq};

/// The configured key, if any; cheap to clone into interceptors and middleware.
#[derive(Clone, Default)]
pub struct ApiKey(Option<Arc<[u8]>>);

impl std::fmt::Debug for ApiKey {
    // Never print the key itself.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "ApiKey(set)"
        } else {
            "ApiKey(none)"
        })
    }
}

impl ApiKey {
    /// `None` or an empty string leaves the service open.
    pub fn new(key: Option<&str>) -> Self {
        Self(
            key.filter(|k| !k.is_empty())
                .map(|k| Arc::from(k.as_bytes())),
        )
    }

    /// Whether a key is required.
    pub fn is_required(&self) -> bool {
        self.0.is_some()
    }

    /// Checks an `authorization` header value (`Bearer <key>`). The time taken depends only on
    /// the configured key's length, never on how much of a guess matches.
    pub fn allows(&self, authorization: Option<&[u8]>) -> bool {
        let Some(key) = &self.0 else { return true };
        let Some(given) = authorization.and_then(|h| h.strip_prefix(b"Bearer ")) else {
            return false;
        };
        let mut equal = Choice::from((given.len() == key.len()) as u8);
        for (i, k) in key.iter().enumerate() {
            equal &= k.ct_eq(given.get(i).unwrap_or(&0));
        }
        equal.into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_key_is_checked() {
        let open = ApiKey::new(None);
        assert!(open.allows(None));
        let k = ApiKey::new(Some("s3cret"));
        assert!(k.allows(Some(b"Bearer s3cret")));
        assert!(!k.allows(Some(b"Bearer s3cre")));
        assert!(!k.allows(Some(b"Bearer s3cret!")));
        assert!(!k.allows(Some(b"s3cret")));
        assert!(!k.allows(None));
        assert_eq!(format!("{k:?}"), "ApiKey(set)");
    }
}
