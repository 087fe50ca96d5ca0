//! Parameters by name: every number in the agent's configuration, addressed as
//! `controller.gains.lambda3` or `supervisor.max_hold_s`, read and set through the
//! `cmd/params` queryable. A set is all or nothing: each value must be finite, name an
//! existing number, and leave a configuration that validates.

use super::AgentConfig;
use serde_json::Value;
use std::collections::BTreeMap;

/// Every numeric leaf of the configuration.
pub fn flatten(cfg: &AgentConfig) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    if let Ok(v) = serde_json::to_value(cfg) {
        walk("", &v, &mut out);
    }
    out
}

fn walk(prefix: &str, v: &Value, out: &mut BTreeMap<String, f64>) {
    match v {
        Value::Object(map) => {
            for (k, v) in map {
                let name = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                walk(&name, v, out);
            }
        }
        Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                walk(&format!("{prefix}.{i}"), v, out);
            }
        }
        Value::Number(n) => {
            if let Some(x) = n.as_f64() {
                out.insert(prefix.to_string(), x);
            }
        }
        _ => {}
    }
}

/// The configuration with `values` applied, or why each rejected name is rejected.
pub fn apply(cfg: &AgentConfig, values: &BTreeMap<String, f64>) -> Result<AgentConfig, BTreeMap<String, String>> {
    let mut rejected = BTreeMap::new();
    let Ok(mut root) = serde_json::to_value(cfg) else {
        rejected.insert("*".into(), "configuration not serializable".into());
        return Err(rejected);
    };
    for (name, value) in values {
        if !value.is_finite() {
            rejected.insert(name.clone(), "not a finite number".into());
            continue;
        }
        let Some(slot) = name.split('.').try_fold(&mut root, |node, part| match node {
            Value::Object(map) => map.get_mut(part),
            Value::Array(items) => part.parse::<usize>().ok().and_then(|i| items.get_mut(i)),
            _ => None,
        }) else {
            rejected.insert(name.clone(), "no such parameter".into());
            continue;
        };
        let Value::Number(old) = slot else {
            rejected.insert(name.clone(), "not a number parameter".into());
            continue;
        };
        let new = if old.is_f64() {
            serde_json::Number::from_f64(*value).map(Value::Number)
        } else if value.fract() == 0.0 && *value >= 0.0 {
            Some(Value::Number(serde_json::Number::from(*value as u64)))
        } else {
            None
        };
        match new {
            Some(n) => *slot = n,
            None => {
                rejected.insert(name.clone(), "must be a whole number".into());
            }
        }
    }
    if !rejected.is_empty() {
        return Err(rejected);
    }
    let new: AgentConfig = match serde_json::from_value(root) {
        Ok(c) => c,
        Err(e) => {
            rejected.insert("*".into(), e.to_string());
            return Err(rejected);
        }
    };
    if let Err(e) = new.validate() {
        // Each name the validation error is about is refused with it; when it names none of
        // them, every name is (the values are refused together).
        let named: Vec<&String> = values.keys().filter(|n| e.contains(n.as_str())).collect();
        if named.is_empty() {
            for name in values.keys() {
                rejected.insert(name.clone(), format!("the configuration would not validate: {e}"));
            }
        } else {
            for name in named {
                rejected.insert(name.clone(), e.clone());
            }
        }
        return Err(rejected);
    }
    Ok(new)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_read_and_set_all_or_nothing() {
        let cfg = AgentConfig::default();
        let all = flatten(&cfg);
        assert_eq!(all.get("controller.gains.lambda3"), Some(&cfg.controller.gains.lambda3));
        assert!(all.contains_key("supervisor.max_hold_s"));
        let ok = BTreeMap::from([("controller.gains.lambda3".to_string(), 0.01)]);
        let new = apply(&cfg, &ok).expect("applies");
        assert_eq!(new.controller.gains.lambda3, 0.01);
        let bad = BTreeMap::from([
            ("controller.gains.lambda3".to_string(), 0.02),
            ("controller.gains.nope".to_string(), 1.0),
            ("controller.gains.m_d".to_string(), f64::NAN),
        ]);
        let why = apply(&cfg, &bad).expect_err("rejected");
        assert_eq!(why.len(), 2, "{why:?}");
        // A value that does not validate (a negative mass) is refused whole.
        let invalid = BTreeMap::from([
            ("controller.gains.m_d".to_string(), -1.0),
            ("controller.gains.lambda3".to_string(), 0.02),
        ]);
        let why = apply(&cfg, &invalid).expect_err("invalid");
        // Refused per name: one entry each, never one joined key.
        assert!(why.keys().all(|k| values_named(&invalid, k)), "{why:?}");
        assert!(why.contains_key("controller.gains.m_d"), "{why:?}");
    }

    fn values_named(values: &BTreeMap<String, f64>, key: &str) -> bool {
        values.contains_key(key)
    }
}
