//! One commander per vehicle: the agent's command lease (docs/protocol.md, "The command
//! lease"). Pure: the agent feeds it the grounds' liveliness and each command's sender,
//! with its own clock.
//!
//! - A ground commands (`cmd/force`, `cmd/mode`, a parameter set) only while it holds the
//!   lease. A free lease goes to the first ground that commands, if its liveliness token
//!   `alive/ground/<sender>` is up: the agent watches its commander, so a sender it cannot
//!   watch never commands.
//! - Every admitted command renews it. It ends when its holder's token goes (the ground
//!   exited or its link is lost), when the holder releases it, or when a takeover moves it;
//!   and it lapses after `lapse_s` without a command while the vehicle hovers (an
//!   abandoned station). While the vehicle works (align … retreat) only the holder's loss
//!   ends it.
//! - Anyone else's command is refused with a reason naming the holder, and counted.
//!   A takeover is explicit (`cmd/lease`, `take_over`) and the holder sees it in the
//!   telemetry. One exception, for safety: a command that only ends a task (`stop`,
//!   `hold`, `retreat`) is taken from any live ground, without taking the lease
//!   ([`CommandLease::check_stop`]): any operator may stop any vehicle.
//! - [`CommandLease::commander_alive`] is the supervisor's "ground alive": an observer's
//!   token never stands in for the commander's.

use crate::keys::GroundId;
use crate::message::LeaseTelemetry;
use std::collections::BTreeSet;

/// The lease's default lapse: no command for this long while hovering, s.
pub const DEFAULT_LAPSE_S: f64 = 30.0;

/// Why a command was refused by the lease (counted, never applied).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LeaseRefusal {
    #[error("vehicle commanded by {holder} (command lease); another ground takes over explicitly")]
    HeldBy { holder: String },
    #[error("sender `{0}` has no liveliness token alive/ground/{0}: a commanding ground declares one")]
    NotAlive(String),
    #[error("sender `{0}` is not a ground name (1–64 of a–z, 0–9, `-`, `_`)")]
    BadName(String),
}

/// What a command did to the lease.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Granted {
    /// The holder's command: renewed.
    Renewed,
    /// The lease was free and is now the sender's.
    Acquired,
    /// The sender took it over from `from`.
    TookOver { from: String },
    /// Another ground holds it (it took the lease since the check): unchanged.
    HeldByOther,
}

#[derive(Debug, Clone)]
struct Holder {
    id: String,
    renewed_s: f64,
}

#[derive(Debug, Clone)]
pub struct CommandLease {
    lapse_s: f64,
    holder: Option<Holder>,
    /// The grounds whose liveliness tokens are up.
    alive: BTreeSet<String>,
    refused: u64,
    takeovers: u64,
    last_refusal: Option<LeaseRefusal>,
}

impl CommandLease {
    pub fn new(lapse_s: f64) -> Self {
        CommandLease {
            lapse_s,
            holder: None,
            alive: BTreeSet::new(),
            refused: 0,
            takeovers: 0,
            last_refusal: None,
        }
    }

    pub fn holder(&self) -> Option<&str> {
        self.holder.as_ref().map(|h| h.id.as_str())
    }

    /// A ground's token appeared.
    pub fn ground_up(&mut self, id: &str) {
        self.alive.insert(id.to_string());
    }

    /// A ground's token went; if it held the lease, the lease is free and the commander
    /// is gone (returns true).
    pub fn ground_down(&mut self, id: &str) -> bool {
        self.alive.remove(id);
        if self.holder() == Some(id) {
            self.holder = None;
            return true;
        }
        false
    }

    /// Whether the vehicle's commander is alive: false with no commander.
    pub fn commander_alive(&self) -> bool {
        self.holder().is_some_and(|h| self.alive.contains(h))
    }

    /// Lapses the lease of a silent holder while the vehicle hovers (once per tick).
    /// Returns the holder whose lease lapsed.
    pub fn tick(&mut self, now_s: f64, hovering: bool) -> Option<String> {
        let lapsed = hovering && self.holder.as_ref().is_some_and(|h| now_s - h.renewed_s > self.lapse_s);
        if lapsed {
            return self.holder.take().map(|h| h.id);
        }
        None
    }

    /// Whether `sender` may command now (nothing changes: [`CommandLease::renew`] once the
    /// command is through the rest of its checks). A refusal is counted.
    pub fn check(&mut self, sender: &str) -> Result<(), LeaseRefusal> {
        let refusal = match &self.holder {
            Some(h) if h.id == sender => return Ok(()),
            Some(h) => LeaseRefusal::HeldBy { holder: h.id.clone() },
            None if GroundId::new(sender).is_err() => LeaseRefusal::BadName(sender.to_string()),
            None if !self.alive.contains(sender) => LeaseRefusal::NotAlive(sender.to_string()),
            None => return Ok(()),
        };
        Err(self.refuse(refusal))
    }

    /// Whether `sender` may send a command that only ends a task (`stop`, `hold`,
    /// `retreat`): any live ground may, holder or not. Ok(true): from the holder or taking
    /// a free lease (renew it as any command); Ok(false): another ground's stop, to apply
    /// without touching the lease.
    pub fn check_stop(&mut self, sender: &str) -> Result<bool, LeaseRefusal> {
        match &self.holder {
            Some(h) if h.id != sender && self.alive.contains(sender) => Ok(false),
            _ => self.check(sender).map(|()| true),
        }
    }

    /// A command from `sender` was admitted at `now_s`: its lease, renewed or acquired
    /// (after [`CommandLease::check`] passed; another's lease is never taken here).
    pub fn renew(&mut self, sender: &str, now_s: f64) -> Granted {
        match &mut self.holder {
            Some(h) if h.id == sender => {
                h.renewed_s = now_s;
                Granted::Renewed
            }
            Some(_) => Granted::HeldByOther,
            None => {
                self.holder = Some(Holder {
                    id: sender.to_string(),
                    renewed_s: now_s,
                });
                Granted::Acquired
            }
        }
    }

    /// `sender` takes the lease, from whoever holds it. It must be a live ground.
    pub fn take_over(&mut self, sender: &str, now_s: f64) -> Result<Granted, LeaseRefusal> {
        if GroundId::new(sender).is_err() {
            return Err(self.refuse(LeaseRefusal::BadName(sender.to_string())));
        }
        if !self.alive.contains(sender) {
            return Err(self.refuse(LeaseRefusal::NotAlive(sender.to_string())));
        }
        let previous = self.holder.replace(Holder {
            id: sender.to_string(),
            renewed_s: now_s,
        });
        Ok(match previous {
            Some(p) if p.id != sender => {
                self.takeovers += 1;
                Granted::TookOver { from: p.id }
            }
            Some(_) => Granted::Renewed,
            None => Granted::Acquired,
        })
    }

    /// The holder gives the lease up (a station exiting). From anyone else: refused.
    pub fn release(&mut self, sender: &str) -> Result<(), LeaseRefusal> {
        match &self.holder {
            Some(h) if h.id == sender => {
                self.holder = None;
                Ok(())
            }
            Some(h) => {
                let holder = h.id.clone();
                Err(self.refuse(LeaseRefusal::HeldBy { holder }))
            }
            None => Ok(()),
        }
    }

    fn refuse(&mut self, refusal: LeaseRefusal) -> LeaseRefusal {
        self.refused += 1;
        self.last_refusal = Some(refusal.clone());
        refusal
    }

    pub fn refused(&self) -> u64 {
        self.refused
    }

    /// The telemetry's view.
    pub fn telemetry(&self) -> LeaseTelemetry {
        LeaseTelemetry {
            holder: self.holder().map(str::to_string),
            grounds: self.alive.len() as u64,
            refused: self.refused,
            takeovers: self.takeovers,
            last_refusal: self.last_refusal.as_ref().map(ToString::to_string),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lease_with(grounds: &[&str]) -> CommandLease {
        let mut l = CommandLease::new(DEFAULT_LAPSE_S);
        for g in grounds {
            l.ground_up(g);
        }
        l
    }

    /// Given two live grounds, when the first commands, then it holds the lease and the
    /// second is refused with the holder's name, counted, until the first's token goes.
    #[test]
    fn the_first_commander_holds_and_others_are_refused_by_name() {
        let mut l = lease_with(&["ground-a", "ground-b"]);
        assert!(!l.commander_alive(), "no commander yet");
        assert_eq!(l.check("ground-a"), Ok(()));
        assert_eq!(l.renew("ground-a", 1.0), Granted::Acquired);
        assert!(l.commander_alive());
        let refusal = l.check("ground-b").expect_err("held");
        assert_eq!(
            refusal,
            LeaseRefusal::HeldBy {
                holder: "ground-a".into()
            }
        );
        assert!(refusal.to_string().contains("ground-a"));
        assert_eq!(l.refused(), 1);
        assert_eq!(l.check("ground-a"), Ok(()));
        assert_eq!(l.renew("ground-a", 2.0), Granted::Renewed);
        // An observer leaving changes nothing; the holder leaving frees the lease and the
        // commander is gone (even with another ground still up).
        assert!(!l.ground_down("ground-b"));
        assert!(l.commander_alive());
        l.ground_up("ground-b");
        assert!(l.ground_down("ground-a"));
        assert!(!l.commander_alive());
        assert_eq!(l.holder(), None);
        assert_eq!(l.check("ground-b"), Ok(()));
        let t = l.telemetry();
        assert_eq!((t.holder, t.grounds, t.refused, t.takeovers), (None, 1, 1, 0));
        assert!(t.last_refusal.is_some_and(|r| r.contains("ground-a")));
    }

    /// Given a holder, when another live ground stops the vehicle, then the stop is taken
    /// and the lease stays the holder's; a sender the agent cannot watch is refused.
    #[test]
    fn any_live_ground_may_stop_but_only_the_holder_commands() {
        let mut l = lease_with(&["ground-a", "ground-b"]);
        l.check("ground-a").expect("free");
        l.renew("ground-a", 0.0);
        assert_eq!(l.check_stop("ground-b"), Ok(false));
        assert_eq!(l.holder(), Some("ground-a"));
        assert_eq!(l.refused(), 0, "a stop is not a refusal");
        assert_eq!(l.check_stop("ground-a"), Ok(true));
        assert!(l.check_stop("ground-x").is_err(), "not a live ground");
        assert!(l.check("ground-b").is_err(), "anything else is still refused");
        assert_eq!(l.refused(), 2);
        // With the lease free, a stop takes it as any command does.
        l.release("ground-a").expect("holder");
        assert_eq!(l.check_stop("ground-b"), Ok(true));
    }

    #[test]
    fn a_sender_the_agent_cannot_watch_never_commands() {
        let mut l = lease_with(&["ground-a"]);
        assert_eq!(l.check("ground-x"), Err(LeaseRefusal::NotAlive("ground-x".into())));
        for bad in ["a/b", "*", "", "Ground", "x y"] {
            assert_eq!(l.check(bad), Err(LeaseRefusal::BadName(bad.into())), "{bad:?}");
            assert!(l.take_over(bad, 0.0).is_err());
        }
        assert!(l.take_over("ground-x", 0.0).is_err());
        assert_eq!(l.holder(), None);
        assert_eq!(l.refused(), 12);
    }

    /// A takeover moves the lease at once and is counted; the old holder is refused after.
    #[test]
    fn a_takeover_is_explicit_and_counted() {
        let mut l = lease_with(&["ground-a", "ground-b"]);
        l.check("ground-a").expect("free");
        l.renew("ground-a", 0.0);
        assert_eq!(
            l.take_over("ground-b", 1.0),
            Ok(Granted::TookOver {
                from: "ground-a".into()
            })
        );
        assert_eq!(l.holder(), Some("ground-b"));
        assert!(l.check("ground-a").is_err());
        assert_eq!(l.renew("ground-a", 1.5), Granted::HeldByOther, "renewing never takes");
        assert_eq!(l.holder(), Some("ground-b"));
        assert!(l.release("ground-a").is_err(), "only the holder releases");
        assert_eq!(l.take_over("ground-b", 2.0), Ok(Granted::Renewed));
        assert_eq!(l.telemetry().takeovers, 1);
        assert_eq!(l.release("ground-b"), Ok(()));
        assert_eq!(l.holder(), None);
        assert_eq!(l.take_over("ground-a", 3.0), Ok(Granted::Acquired));
        assert_eq!(l.telemetry().takeovers, 1);
    }

    /// A silent holder's lease lapses while hovering, never while the vehicle works.
    #[test]
    fn a_silent_holder_lapses_only_in_hover() {
        let mut l = lease_with(&["ground-a", "ground-b"]);
        l.check("ground-a").expect("free");
        l.renew("ground-a", 0.0);
        assert_eq!(l.tick(DEFAULT_LAPSE_S, true), None, "not yet");
        assert_eq!(l.tick(DEFAULT_LAPSE_S + 5.0, false), None, "working");
        assert_eq!(l.holder(), Some("ground-a"));
        l.check("ground-a").expect("held");
        l.renew("ground-a", 40.0);
        assert_eq!(l.tick(40.0 + DEFAULT_LAPSE_S + 0.1, true), Some("ground-a".into()));
        assert_eq!(l.check("ground-b"), Ok(()));
    }
}
