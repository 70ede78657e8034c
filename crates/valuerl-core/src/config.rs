//! Layered configuration: a preset (a config struct's own values), overridden by any subset
//! of its fields given as JSON (a user's `--config FILE`), then by command-line flags.

use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::Value;

/// Deep-merges `over` into `base`: objects merge key by key, anything else replaces.
pub fn merge_json(base: &mut Value, over: &Value) {
    match (base, over) {
        (Value::Object(b), Value::Object(o)) => {
            for (k, v) in o {
                merge_json(b.entry(k.clone()).or_insert(Value::Null), v);
            }
        }
        (b, o) => *b = o.clone(),
    }
}

/// `cfg` with the fields of `over` (any subset, nested as in `cfg`) overriding its own. A
/// field `cfg` does not have, or a value of the wrong type, is an error naming it when the
/// config type refuses unknown fields (valuerl's do).
pub fn with_overrides<T: Serialize + DeserializeOwned>(
    cfg: &T,
    over: &Value,
) -> Result<T, serde_json::Error> {
    let mut base = serde_json::to_value(cfg)?;
    merge_json(&mut base, over);
    serde_json::from_value(base)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        a: u32,
        b: String,
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        inner: Inner,
        steps: u64,
    }

    #[test]
    fn overrides_replace_only_the_fields_they_name() {
        let cfg = Outer {
            inner: Inner {
                a: 1,
                b: "x".into(),
            },
            steps: 10,
        };
        let out = with_overrides(&cfg, &serde_json::json!({"inner": {"a": 5}})).unwrap();
        assert_eq!(
            out.inner,
            Inner {
                a: 5,
                b: "x".into()
            }
        );
        assert_eq!(out.steps, 10);
        let e = with_overrides(&cfg, &serde_json::json!({"inner": {"c": 1}})).unwrap_err();
        assert!(e.to_string().contains("unknown field `c`"), "{e}");
        let e = with_overrides(&cfg, &serde_json::json!({"steps": "many"})).unwrap_err();
        assert!(e.to_string().contains("invalid type"), "{e}");
    }
}
