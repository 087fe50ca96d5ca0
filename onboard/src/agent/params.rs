//! Parameters by name: every number in the agent's configuration, addressed as
//! `controller.gains.lambda3` or `supervisor.max_hold_s`, read and set through the
//! `cmd/params` queryable, each with the spec its struct declares (unit, range, live or
//! fixed, safety limit; `aerotouch_proto::param`).
//!
//! A set is all or nothing, and only in hover. Each value must name an existing number that
//! the agent takes while it runs, lie in its spec's range, stay at or below its ceiling if
//! it is a safety limit (the value the agent started with: only the configuration file can
//! raise one), and leave a configuration that validates.

use super::AgentConfig;
use aerotouch_proto::message::{ParamReply, ParamRequest};
use aerotouch_proto::param::{self, ParamSpec, Spec};
use aerotouch_proto::Mode;
use serde_json::Value;
use std::collections::BTreeMap;

/// The parameters' specs and the safety limits' ceilings, fixed when the agent starts.
#[derive(Debug, Clone)]
pub struct Catalog {
    specs: BTreeMap<String, Spec>,
    /// Each safety limit's start-up value, by leaf name (`supervisor.max_derivatives.2`).
    ceilings: BTreeMap<String, f64>,
}

/// What a request does: the reply, and the configuration to run with if a set applied.
#[derive(Debug, Clone)]
pub struct Answer {
    pub reply: ParamReply,
    pub applied: Option<AgentConfig>,
}

impl Catalog {
    /// The specs, with the ceilings of `started`: the configuration the agent started with.
    pub fn new(started: &AgentConfig) -> Self {
        let specs = AgentConfig::param_specs();
        let ceilings = values(started)
            .into_iter()
            .filter(|(name, _)| param::spec_of(&specs, name).is_some_and(|s| s.safety))
            .collect();
        Catalog { specs, ceilings }
    }

    fn spec(&self, leaf: &str) -> Option<&Spec> {
        param::spec_of(&self.specs, leaf)
    }

    /// The wire spec of a leaf, its ceiling filled in.
    fn wire_spec(&self, leaf: &str) -> Option<ParamSpec> {
        self.spec(leaf).map(|s| s.to_wire(self.ceilings.get(leaf).copied()))
    }

    fn reply(&self, values: BTreeMap<String, f64>, rejected: BTreeMap<String, String>) -> ParamReply {
        let specs = values
            .keys()
            .filter_map(|k| self.wire_spec(k).map(|s| (k.clone(), s)))
            .collect();
        ParamReply {
            values,
            rejected,
            specs,
        }
    }

    fn refuse(&self, rejected: BTreeMap<String, String>) -> Answer {
        Answer {
            reply: self.reply(BTreeMap::new(), rejected),
            applied: None,
        }
    }

    /// The answer to `request` with the agent running `cfg` in `mode`.
    pub fn answer(&self, cfg: &AgentConfig, mode: Mode, request: &ParamRequest) -> Answer {
        let all = values(cfg);
        match request {
            ParamRequest::Get { names } => {
                let mut rejected = BTreeMap::new();
                let values = if names.is_empty() {
                    all
                } else {
                    names
                        .iter()
                        .filter_map(|n| match all.get(n) {
                            Some(v) => Some((n.clone(), *v)),
                            None => {
                                rejected.insert(n.clone(), "no such parameter".into());
                                None
                            }
                        })
                        .collect()
                };
                Answer {
                    reply: self.reply(values, rejected),
                    applied: None,
                }
            }
            ParamRequest::Set { values } => {
                if mode != Mode::Hover {
                    return self.refuse(
                        values
                            .keys()
                            .map(|n| (n.clone(), format!("parameters change only in hover (now {mode})")))
                            .collect(),
                    );
                }
                match self.apply(cfg, values) {
                    Ok(new) => {
                        let now = self::values(&new);
                        let set = values
                            .keys()
                            .filter_map(|k| now.get(k).map(|v| (k.clone(), *v)))
                            .collect();
                        Answer {
                            reply: self.reply(set, BTreeMap::new()),
                            applied: Some(new),
                        }
                    }
                    Err(rejected) => self.refuse(rejected),
                }
            }
        }
    }

    /// Why `value` may not be set for `name`, if it may not (before the whole
    /// configuration is validated).
    fn refusal(&self, name: &str, value: f64) -> Option<String> {
        let Some(spec) = self.spec(name) else {
            return Some("no such parameter".into());
        };
        if !spec.live {
            return Some(
                "fixed while the agent runs (rates, camera, board, vision, arm, target, joints): restart it with the new configuration"
                    .into(),
            );
        }
        if let Err(e) = spec.check(name, value) {
            return Some(e.expected);
        }
        match self.ceilings.get(name) {
            Some(&ceiling) if value > ceiling => Some(format!(
                "a safety limit: at most {ceiling} {}, the value the agent started with (only its configuration file can raise it)",
                spec.unit
            )),
            _ => None,
        }
    }

    /// The configuration with `values` applied, or why each refused name is refused.
    fn apply(
        &self,
        cfg: &AgentConfig,
        values: &BTreeMap<String, f64>,
    ) -> Result<AgentConfig, BTreeMap<String, String>> {
        let mut rejected: BTreeMap<String, String> = values
            .iter()
            .filter_map(|(name, &v)| self.refusal(name, v).map(|why| (name.clone(), why)))
            .collect();
        if !rejected.is_empty() {
            return Err(rejected);
        }
        let Ok(mut root) = serde_json::to_value(cfg) else {
            rejected.insert("*".into(), "configuration not serializable".into());
            return Err(rejected);
        };
        for (name, value) in values {
            let slot = name.split('.').try_fold(&mut root, |node, part| match node {
                Value::Object(map) => map.get_mut(part),
                Value::Array(items) => part.parse::<usize>().ok().and_then(|i| items.get_mut(i)),
                _ => None,
            });
            let Some(slot) = slot.filter(|v| v.is_number()) else {
                rejected.insert(name.clone(), "not a number parameter".into());
                continue;
            };
            let new = if slot.is_f64() {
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
            // Each name the validation error is about is refused with it; when it names none
            // of them, every name is (the values are refused together).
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
}

/// Every number of the configuration by name (all finite in a configuration that
/// validated).
pub fn values(cfg: &AgentConfig) -> BTreeMap<String, f64> {
    param::leaves(cfg).into_iter().filter(|(_, v)| v.is_finite()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set(pairs: &[(&str, f64)]) -> ParamRequest {
        ParamRequest::Set {
            values: pairs.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        }
    }

    #[test]
    fn every_number_has_a_spec_and_its_default_is_in_range() {
        let cfg = AgentConfig::default();
        let specs = AgentConfig::param_specs();
        let all = values(&cfg);
        for (name, v) in &all {
            let spec = param::spec_of(&specs, name).unwrap_or_else(|| panic!("{name} has no spec"));
            spec.check(name, *v).expect("default in range");
        }
        // …and every spec names a number.
        for name in specs.keys() {
            assert!(
                all.keys()
                    .any(|leaf| leaf == name || leaf.strip_prefix(name.as_str()).is_some_and(|r| r.starts_with('.'))),
                "{name} names no number"
            );
        }
        assert!(all.len() > 100, "{}", all.len());
    }

    #[test]
    fn names_read_and_set_all_or_nothing() {
        let cfg = AgentConfig::default();
        let catalog = Catalog::new(&cfg);
        let got = catalog.answer(
            &cfg,
            Mode::Hover,
            &ParamRequest::Get {
                names: vec!["controller.gains.lambda3".into(), "nope".into()],
            },
        );
        assert_eq!(
            got.reply.values.get("controller.gains.lambda3"),
            Some(&cfg.controller.gains.lambda3)
        );
        assert_eq!(got.reply.specs["controller.gains.lambda3"].unit, "m/s³");
        assert!(got.reply.rejected.contains_key("nope"));
        let ok = catalog.answer(&cfg, Mode::Hover, &set(&[("controller.gains.lambda3", 0.01)]));
        assert_eq!(ok.applied.expect("applies").controller.gains.lambda3, 0.01);
        assert_eq!(ok.reply.values.get("controller.gains.lambda3"), Some(&0.01));
        let bad = catalog.answer(
            &cfg,
            Mode::Hover,
            &set(&[
                ("controller.gains.lambda3", 0.02),
                ("controller.gains.nope", 1.0),
                ("controller.gains.m_d", f64::NAN),
            ]),
        );
        assert!(bad.applied.is_none() && bad.reply.values.is_empty());
        assert_eq!(bad.reply.rejected.len(), 2, "{:?}", bad.reply.rejected);
        // Out of its spec's range: refused with the range.
        let neg = catalog.answer(&cfg, Mode::Hover, &set(&[("controller.gains.m_d", -1.0)]));
        assert_eq!(neg.reply.rejected["controller.gains.m_d"], "must be finite and > 0");
        // In range but against a rule between values: refused by name.
        let hyst = catalog.answer(
            &cfg,
            Mode::Hover,
            &set(&[("controller.modes.release_threshold_n", 0.5)]),
        );
        assert!(hyst.reply.rejected["controller.modes.release_threshold_n"].contains("hysteresis"));
        // Outside hover nothing changes.
        let track = catalog.answer(&cfg, Mode::Track, &set(&[("controller.gains.lambda3", 0.01)]));
        assert!(track.applied.is_none() && track.reply.rejected["controller.gains.lambda3"].contains("hover"));
    }

    #[test]
    fn fixed_parameters_are_refused_while_running() {
        let cfg = AgentConfig::default();
        let catalog = Catalog::new(&cfg);
        for name in [
            "agent.control_hz",
            "controller.camera.fx_px",
            "board.marker_radius_m",
            "controller.arm.tip_in_tool_m.0",
        ] {
            let a = catalog.answer(&cfg, Mode::Hover, &set(&[(name, 1.0)]));
            assert!(
                a.applied.is_none() && a.reply.rejected[name].starts_with("fixed"),
                "{name}: {:?}",
                a.reply
            );
        }
        let got = catalog.answer(&cfg, Mode::Hover, &ParamRequest::Get { names: vec![] });
        assert!(!got.reply.specs["agent.control_hz"].live && got.reply.specs["controller.gains.k"].live);
        assert_eq!(got.reply.specs.len(), got.reply.values.len());
    }

    #[test]
    fn a_safety_limit_is_lowered_over_the_link_but_never_raised_above_its_start() {
        // Given an agent started with a 6 N force limit,
        let mut started = AgentConfig::default();
        started.controller.modes.force_limit_n = 6.0;
        let catalog = Catalog::new(&started);
        let spec = &catalog
            .answer(&started, Mode::Hover, &ParamRequest::Get { names: vec![] })
            .reply
            .specs;
        assert_eq!(spec["controller.modes.force_limit_n"].ceiling, Some(6.0));
        assert_eq!(spec["controller.gains.k"].ceiling, None);
        assert_eq!(
            spec["supervisor.max_derivatives.3"].ceiling,
            Some(started.supervisor.max_derivatives[3])
        );
        // when a peer sets it above, it is refused and nothing applies;
        let up = catalog.answer(
            &started,
            Mode::Hover,
            &set(&[("controller.modes.force_limit_n", 30.0), ("controller.gains.k", 0.25)]),
        );
        assert!(up.applied.is_none(), "{:?}", up.reply);
        assert!(up.reply.rejected["controller.modes.force_limit_n"].contains("at most 6 N"));
        // lowered, it applies; and back up to its start-up value (not beyond) it applies too.
        let down = catalog.answer(&started, Mode::Hover, &set(&[("controller.modes.force_limit_n", 4.0)]));
        let lowered = down.applied.expect("lowered");
        assert_eq!(lowered.controller.modes.force_limit_n, 4.0);
        let back = catalog.answer(&lowered, Mode::Hover, &set(&[("controller.modes.force_limit_n", 6.0)]));
        assert!(back.applied.is_some(), "{:?}", back.reply);
        let beyond = catalog.answer(&lowered, Mode::Hover, &set(&[("controller.modes.force_limit_n", 6.5)]));
        assert!(beyond.applied.is_none());
    }
}
