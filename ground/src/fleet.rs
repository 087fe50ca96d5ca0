//! One ground station, several vehicles: one Zenoh session (the ground's router), one
//! ground identity, and a [`Station`] per vehicle on that session. Vehicles are found by
//! their agents' liveliness tokens (`aerotouch/*/alive/onboard`), so `--all` is whatever
//! is up, and the list says what each is doing.

use crate::station::{wait_for, Station};
use aerotouch_link::zenoh::sample::SampleKind;
use aerotouch_link::zenoh::Wait;
use aerotouch_link::LinkConfig;
use aerotouch_proto::keys::{Keys, VehicleId, ROOT};
use anyhow::{anyhow, bail, Result};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Which vehicles a command is for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Selection {
    /// These, by name (whether up yet or not).
    Named(Vec<VehicleId>),
    /// Every vehicle whose agent is up.
    All,
}

/// How long `--all` waits for the vehicles to show up before it takes what it has: a
/// vehicle's agent connects within its link's retry period (1 s) of the ground's start.
pub const DISCOVERY_S: f64 = 3.0;

pub struct Fleet {
    session: aerotouch_link::zenoh::Session,
    /// The name this station commands as, the same for every vehicle.
    pub identity: String,
    up: Arc<Mutex<BTreeSet<VehicleId>>>,
    stations: BTreeMap<VehicleId, Arc<Station>>,
    _discovery: aerotouch_link::zenoh::pubsub::Subscriber<()>,
}

impl std::fmt::Debug for Fleet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Fleet")
            .field("identity", &self.identity)
            .field("stations", &self.stations.keys().collect::<Vec<_>>())
            .finish_non_exhaustive()
    }
}

impl Fleet {
    /// Opens the ground's session and starts watching for vehicles.
    pub fn open(link: &LinkConfig) -> Result<Fleet> {
        let session = link.open()?;
        let up: Arc<Mutex<BTreeSet<VehicleId>>> = Arc::default();
        let discovery = {
            let up = up.clone();
            session
                .liveliness()
                .declare_subscriber(format!("{ROOT}/*/alive/onboard"))
                .history(true)
                .callback(move |s| {
                    let Some(vehicle) = vehicle_of(s.key_expr().as_str()) else {
                        return;
                    };
                    if let Ok(mut up) = up.lock() {
                        if s.kind() == SampleKind::Put {
                            up.insert(vehicle);
                        } else {
                            up.remove(&vehicle);
                        }
                    }
                })
                .wait()
                .map_err(|e| anyhow!(e))?
        };
        Ok(Fleet {
            session,
            identity: Station::new_identity(),
            up,
            stations: BTreeMap::new(),
            _discovery: discovery,
        })
    }

    /// The vehicles whose agents are up now.
    pub fn up(&self) -> Vec<VehicleId> {
        self.up.lock().map(|u| u.iter().cloned().collect()).unwrap_or_default()
    }

    /// The station of `vehicle`, made on first use.
    pub fn station(&mut self, vehicle: &VehicleId) -> Result<Arc<Station>> {
        if let Some(s) = self.stations.get(vehicle) {
            return Ok(s.clone());
        }
        let s = Arc::new(Station::attach(
            self.session.clone(),
            Keys::new(vehicle.clone()),
            &self.identity,
        )?);
        self.stations.insert(vehicle.clone(), s.clone());
        Ok(s)
    }

    /// The stations of `selection`, in name order. `All` waits up to `wait` for vehicles
    /// to show up (until one has and none more came for a second), and is an error with
    /// none.
    pub fn select(&mut self, selection: &Selection, wait: Duration, stop: &AtomicBool) -> Result<Vec<Arc<Station>>> {
        let names = match selection {
            Selection::Named(names) => names.clone(),
            Selection::All => {
                let start = std::time::Instant::now();
                let (mut last_n, mut last_change) = (0, start);
                let _ = wait_for("vehicles", wait, stop, &mut || Ok(()), || {
                    let n = self.up().len();
                    if n != last_n {
                        (last_n, last_change) = (n, std::time::Instant::now());
                    }
                    n > 0 && last_change.elapsed() >= Duration::from_secs(1)
                });
                let up = self.up();
                if up.is_empty() {
                    bail!(
                        "--all: no vehicle is up (no agent's liveliness token within {:.0} s)",
                        wait.as_secs_f64()
                    );
                }
                up
            }
        };
        let mut set: Vec<VehicleId> = names;
        set.sort();
        set.dedup();
        set.iter().map(|v| self.station(v)).collect()
    }
}

/// The vehicle in `aerotouch/<vehicle>/alive/onboard`.
fn vehicle_of(key: &str) -> Option<VehicleId> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let name = rest.strip_suffix("/alive/onboard")?;
    VehicleId::new(name).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicles_are_named_by_their_agents_token_key() {
        assert_eq!(
            vehicle_of("aerotouch/uav-2/alive/onboard"),
            Some(VehicleId::new("uav-2").expect("valid"))
        );
        for bad in [
            "aerotouch/uav/alive/ground",
            "aerotouch/a/b/alive/onboard",
            "other/uav/alive/onboard",
            "aerotouch//alive/onboard",
            "aerotouch/UAV/alive/onboard",
        ] {
            assert_eq!(vehicle_of(bad), None, "{bad}");
        }
    }
}
