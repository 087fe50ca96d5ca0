//! Parameter specs: what each number of a configuration is. Each configuration struct
//! declares its numbers beside it (`Gains::PARAMS`, `SupervisorConfig::PARAMS`): the
//! unit, the range a value must lie in, whether the agent takes a new value while it runs
//! (`live`), and whether it is a safety limit (a set over the link may lower it, never
//! raise it above the value the agent started with). The struct's `validate` checks the
//! ranges from the spec ([`check`]); the agent's parameter reply carries the spec
//! ([`ParamSpec`], with the ceiling filled in) so the panel renders from it.

use crate::validate::Invalid;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One number of a configuration struct, declared beside it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spec {
    /// The field's name in its struct. An array field's spec covers each element (`kp`
    /// covers `kp.0`, `kp.1`, `kp.2`).
    pub field: &'static str,
    /// SI unit, as written (`m`, `N`, `s`, `rad/s`, `1/s`); empty for a pure number.
    pub unit: &'static str,
    pub range: Range,
    /// The agent takes a new value over `cmd/params` (in hover); otherwise it is fixed at
    /// start-up.
    pub live: bool,
    /// A safety limit: a set over the link may lower it, never raise it above the value
    /// the agent started with (its ceiling).
    pub safety: bool,
}

/// The values a number may take. Every range excludes NaN and the infinities.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    pub min: Option<f64>,
    /// The value must exceed `min` (not equal it).
    pub min_exclusive: bool,
    pub max: Option<f64>,
    /// The value must stay below `max` (not equal it).
    pub max_exclusive: bool,
}

impl Range {
    pub const FINITE: Range = Range {
        min: None,
        min_exclusive: false,
        max: None,
        max_exclusive: false,
    };

    pub fn contains(&self, v: f64) -> bool {
        v.is_finite()
            && self.min.is_none_or(|m| if self.min_exclusive { v > m } else { v >= m })
            && self.max.is_none_or(|m| if self.max_exclusive { v < m } else { v <= m })
    }

    /// In words, as a refusal says it: `finite and > 0`, `in (0, 2]`.
    pub fn describe(&self) -> String {
        match (self.min, self.max) {
            (None, None) => "finite".into(),
            (Some(lo), None) => format!("finite and {} {lo}", if self.min_exclusive { ">" } else { "≥" }),
            (None, Some(hi)) => format!("finite and {} {hi}", if self.max_exclusive { "<" } else { "≤" }),
            (Some(lo), Some(hi)) => format!(
                "in {}{lo}, {hi}{}",
                if self.min_exclusive { "(" } else { "[" },
                if self.max_exclusive { ")" } else { "]" }
            ),
        }
    }
}

impl Spec {
    const fn new(field: &'static str, unit: &'static str, range: Range) -> Spec {
        Spec {
            field,
            unit,
            range,
            live: true,
            safety: false,
        }
    }

    /// Any finite value.
    pub const fn finite(field: &'static str, unit: &'static str) -> Spec {
        Spec::new(field, unit, Range::FINITE)
    }

    /// Finite and > 0.
    pub const fn positive(field: &'static str, unit: &'static str) -> Spec {
        Spec::above(field, unit, 0.0)
    }

    /// Finite and ≥ 0.
    pub const fn non_negative(field: &'static str, unit: &'static str) -> Spec {
        Spec::at_least(field, unit, 0.0)
    }

    /// Finite and ≥ `lo`.
    pub const fn at_least(field: &'static str, unit: &'static str, lo: f64) -> Spec {
        Spec::new(
            field,
            unit,
            Range {
                min: Some(lo),
                ..Range::FINITE
            },
        )
    }

    /// Finite and > `lo`.
    pub const fn above(field: &'static str, unit: &'static str, lo: f64) -> Spec {
        Spec::new(
            field,
            unit,
            Range {
                min: Some(lo),
                min_exclusive: true,
                ..Range::FINITE
            },
        )
    }

    /// In [lo, hi].
    pub const fn within(field: &'static str, unit: &'static str, lo: f64, hi: f64) -> Spec {
        Spec::new(
            field,
            unit,
            Range {
                min: Some(lo),
                max: Some(hi),
                ..Range::FINITE
            },
        )
    }

    /// The lower bound excluded: (lo, hi] becomes (lo, hi).
    pub const fn open_below(mut self) -> Spec {
        self.range.min_exclusive = true;
        self
    }

    /// The upper bound excluded.
    pub const fn open_above(mut self) -> Spec {
        self.range.max_exclusive = true;
        self
    }

    /// Fixed at start-up: the agent refuses a set over the link.
    pub const fn fixed(mut self) -> Spec {
        self.live = false;
        self
    }

    /// A safety limit: a set over the link cannot raise it above its start-up value.
    pub const fn safety(mut self) -> Spec {
        self.safety = true;
        self
    }

    /// `value` of `key` within the range, or why not.
    pub fn check(&self, key: &str, value: f64) -> Result<(), Invalid> {
        if self.range.contains(value) {
            Ok(())
        } else {
            Err(Invalid::new(key, value, format!("must be {}", self.range.describe())))
        }
    }

    /// The wire form, with the ceiling a safety limit has (`None` for the others).
    pub fn to_wire(&self, ceiling: Option<f64>) -> ParamSpec {
        ParamSpec {
            unit: self.unit.to_string(),
            min: self.range.min,
            min_exclusive: self.range.min_exclusive,
            max: self.range.max,
            max_exclusive: self.range.max_exclusive,
            live: self.live,
            ceiling: if self.safety { ceiling } else { None },
        }
    }
}

/// A struct's specs under a name: `("gains", Gains::PARAMS)` in the controller's groups.
pub type Group = (&'static str, &'static [Spec]);

/// A parameter's spec on the wire, in the agent's `param_reply` (docs/protocol.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamSpec {
    pub unit: String,
    pub min: Option<f64>,
    pub min_exclusive: bool,
    pub max: Option<f64>,
    pub max_exclusive: bool,
    /// The agent takes a new value while it runs (in hover).
    pub live: bool,
    /// A safety limit's ceiling: a set may not go above it (the value the agent started
    /// with); `None`: not a safety limit.
    pub ceiling: Option<f64>,
}

/// Every numeric leaf of a serializable configuration, by its dotted name
/// (`gains.lambda3`, `position.kp.0`). A value serde cannot write as a number (NaN, an
/// infinity) is there as NaN.
pub fn leaves<T: Serialize>(cfg: &T) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    if let Ok(v) = serde_json::to_value(cfg) {
        walk("", &v, &mut out);
    }
    out
}

fn walk(prefix: &str, v: &serde_json::Value, out: &mut BTreeMap<String, f64>) {
    use serde_json::Value;
    let name = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    match v {
        Value::Object(map) => map.iter().for_each(|(k, v)| walk(&name(k), v, out)),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .for_each(|(i, v)| walk(&name(&i.to_string()), v, out)),
        Value::Number(n) => {
            out.insert(prefix.to_string(), n.as_f64().unwrap_or(f64::NAN));
        }
        // serde_json writes a non-finite f64 as null; our configurations have no optional
        // numbers, so a null is one of those.
        Value::Null => {
            out.insert(prefix.to_string(), f64::NAN);
        }
        _ => {}
    }
}

/// The spec of a leaf (`controller.position.kp.2`) among `specs`, keyed by full field
/// name (`controller.position.kp`): its own, or its array's.
pub fn spec_of<'a>(specs: &'a BTreeMap<String, Spec>, leaf: &str) -> Option<&'a Spec> {
    specs.get(leaf).or_else(|| {
        let (array, index) = leaf.rsplit_once('.')?;
        index.parse::<usize>().ok()?;
        specs.get(array)
    })
}

/// The groups' specs by full field name (`{prefix}.{group}.{field}`).
pub fn by_name(prefix: &str, groups: &[Group]) -> BTreeMap<String, Spec> {
    let mut out = BTreeMap::new();
    for (group, specs) in groups {
        for spec in *specs {
            let name = [prefix, group, spec.field]
                .iter()
                .filter(|p| !p.is_empty())
                .copied()
                .collect::<Vec<_>>()
                .join(".");
            out.insert(name, *spec);
        }
    }
    out
}

/// Every number of `cfg` in its spec's range (`prefix` names `cfg` in the errors, `groups`
/// its structs' specs: `("", Self::PARAMS)` for a flat struct). A number without a spec is
/// refused too: a field added without one fails its struct's tests.
pub fn check<T: Serialize>(prefix: &str, cfg: &T, groups: &[Group]) -> Result<(), Invalid> {
    let specs = by_name("", groups);
    for (leaf, value) in leaves(cfg) {
        let key = if prefix.is_empty() {
            leaf.clone()
        } else {
            format!("{prefix}.{leaf}")
        };
        match spec_of(&specs, &leaf) {
            Some(spec) => spec.check(&key, value)?,
            None => return Err(Invalid::new(key, value, "a number without a parameter spec")),
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Inner {
        gain: f64,
        pair: [f64; 2],
        count: u32,
    }

    #[derive(Serialize)]
    struct Outer {
        inner: Inner,
        limit_n: f64,
    }

    const INNER: &[Spec] = &[
        Spec::positive("gain", "1/s"),
        Spec::within("pair", "m", -1.0, 1.0),
        Spec::at_least("count", "", 1.0).fixed(),
    ];
    const OUTER: &[Spec] = &[Spec::within("limit_n", "N", 0.0, 10.0).open_below().safety()];
    const GROUPS: &[Group] = &[("inner", INNER), ("", OUTER)];

    fn outer(gain: f64, pair: [f64; 2], limit_n: f64) -> Outer {
        Outer {
            inner: Inner { gain, pair, count: 3 },
            limit_n,
        }
    }

    #[test]
    fn ranges_include_and_exclude_their_ends_as_declared() {
        let r = Spec::within("x", "", 0.0, 2.0).open_below().range;
        assert!(!r.contains(0.0) && r.contains(1e-9) && r.contains(2.0) && !r.contains(2.0 + 1e-9));
        assert!(!r.contains(f64::NAN));
        assert_eq!(r.describe(), "in (0, 2]");
        assert_eq!(Spec::positive("x", "").range.describe(), "finite and > 0");
        assert_eq!(Spec::non_negative("x", "").range.describe(), "finite and ≥ 0");
        assert!(!Range::FINITE.contains(f64::INFINITY) && Range::FINITE.contains(-1e300));
        let e = Spec::positive("x", "").check("a.x", -2.0).expect_err("negative");
        assert_eq!(e.to_string(), "a.x = -2: must be finite and > 0");
    }

    #[test]
    fn check_walks_every_number_and_names_the_full_key() {
        assert_eq!(check("cfg", &outer(1.0, [0.5, -0.5], 5.0), GROUPS), Ok(()));
        let e = check("cfg", &outer(1.0, [0.5, 1.5], 5.0), GROUPS).expect_err("pair.1");
        assert_eq!(e.key, "cfg.inner.pair.1");
        // NaN reaches the check (serde writes it as null) and is refused.
        let e = check("cfg", &outer(f64::NAN, [0.0, 0.0], 5.0), GROUPS).expect_err("NaN");
        assert_eq!(e.key, "cfg.inner.gain");
        let e = check("cfg", &outer(1.0, [0.0, 0.0], 0.0), GROUPS).expect_err("open below");
        assert_eq!(e.key, "cfg.limit_n");
        // A number nobody declared is refused.
        let e = check("cfg", &outer(1.0, [0.0, 0.0], 5.0), &GROUPS[..1]).expect_err("undeclared");
        assert_eq!(
            (e.key.as_str(), e.expected.as_str()),
            ("cfg.limit_n", "a number without a parameter spec")
        );
    }

    #[test]
    fn leaves_and_specs_by_name() {
        let names: Vec<String> = leaves(&outer(1.0, [0.0, 0.0], 5.0)).into_keys().collect();
        assert_eq!(
            names,
            ["inner.count", "inner.gain", "inner.pair.0", "inner.pair.1", "limit_n"]
        );
        let specs = by_name("top", GROUPS);
        assert_eq!(spec_of(&specs, "top.inner.pair.1").map(|s| s.unit), Some("m"));
        assert_eq!(spec_of(&specs, "top.inner.pair"), specs.get("top.inner.pair"));
        assert!(spec_of(&specs, "top.inner.nope.1").is_none());
        assert!(!specs["top.inner.count"].live && specs["top.limit_n"].safety);
        let wire = specs["top.limit_n"].to_wire(Some(8.0));
        assert_eq!(
            (wire.ceiling, wire.min, wire.min_exclusive, wire.max),
            (Some(8.0), Some(0.0), true, Some(10.0))
        );
        assert_eq!(specs["top.inner.gain"].to_wire(Some(8.0)).ceiling, None);
    }
}
