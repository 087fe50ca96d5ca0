//! The live Rerun recording: a thread per vehicle that takes what its station hears (its
//! [`Station::tap`]) and logs it with [`aerotouch_viz::Recorder`], all into one recording;
//! with several vehicles each is under its own entity path (`<vehicle>/world/…`,
//! `<vehicle>/plots/…`). The vehicle's geometry (arm, camera) comes from the agent's
//! parameters, asked once it is connected.

use crate::station::{Station, Update};
use aerotouch_link::tracing::{info, warn};
use aerotouch_viz::scene::Geometry;
use aerotouch_viz::{Clock, Recorder, Sink, State};
use anyhow::Result;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The recorders' threads; dropping it flushes the recording.
#[derive(Debug)]
pub struct Viewer {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Viewer {
    /// Starts logging to `sink` (`None` for `off`). A viewer that cannot be started is an
    /// error: the caller says so and goes on without it.
    pub fn start(stations: &[Arc<Station>], sink: &Sink, memory_limit: &str) -> Result<Option<Viewer>> {
        let names: Vec<String> = stations.iter().map(|s| s.keys.vehicle().to_string()).collect();
        let name = match names.as_slice() {
            [one] => format!("vehicle {one}"),
            several => format!("vehicles {}", several.join(", ")),
        };
        let Some(rec) = sink.open_for("aerotouch", &name, memory_limit, &names)? else {
            return Ok(None);
        };
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        for station in stations {
            let under = if stations.len() > 1 {
                station.keys.vehicle().to_string()
            } else {
                String::new()
            };
            let recorder = Recorder::under(rec.clone(), Clock::Unix, &under)?;
            threads.push(record(station, recorder, &stop)?);
        }
        Ok(Some(Viewer { stop, threads }))
    }
}

/// The thread that logs what `station` hears until `stop`.
fn record(
    station: &Arc<Station>,
    mut recorder: Recorder,
    stop: &Arc<AtomicBool>,
) -> Result<std::thread::JoinHandle<()>> {
    let updates = station.tap(512);
    let images = station.want_images()?;
    let features = station.want_features()?;
    let vehicle = station.keys.vehicle().to_string();
    let thread = {
        let (station, stop) = (station.clone(), stop.clone());
        std::thread::Builder::new().name("rerun".into()).spawn(move || {
            // The frames and features are wanted for as long as this records.
            let (_images, _features) = (images, features);
            let mut geometry = GeometryWatch::default();
            while !stop.load(Ordering::Relaxed) {
                let Ok(update) = updates.recv_timeout(Duration::from_millis(100)) else {
                    continue;
                };
                match update {
                    Update::State { body, .. } => {
                        if let Some(g) = geometry.poll(&station) {
                            recorder.set_geometry(g);
                        }
                        recorder.state(&State::from(&*body));
                    }
                    Update::Features(f) => recorder.features(&f),
                    Update::Image { header, pixels } => {
                        recorder.image(header.capture_time_s, header.width_px, header.height_px, &pixels)
                    }
                    Update::Agent(up) => {
                        if !up {
                            geometry.reset();
                        }
                    }
                    Update::Haptic(h) => recorder.haptic(&aerotouch_viz::HapticSample {
                        time_s: h.time_s,
                        displacement_m: h.displacement_m,
                        f_d_target_n: h.f_d_target_n,
                        reflected_n: h.reflected_n,
                        rendered_n: h.rendered_n,
                        observed_j: h.observed_j,
                    }),
                }
            }
            if let Err(e) = recorder.flush() {
                warn!("rerun: {e:#}");
            }
            let l = recorder.logged;
            info!(
                vehicle,
                "rerun: logged {} series rows, {} scenes, {} feature sets, {} images ({} errors) of vehicle {vehicle}",
                l.series,
                l.scenes,
                l.features,
                l.images,
                l.errors
            );
        })?
    };
    Ok(thread)
}

/// The vehicle's geometry, asked of the agent once per connection (again every 5 s until
/// it answers).
#[derive(Debug, Default)]
pub struct GeometryWatch {
    known: bool,
    asked: Option<Instant>,
}

impl GeometryWatch {
    /// The geometry when it has just been learned; `None` otherwise (known already, or
    /// not yet).
    pub fn poll(&mut self, station: &Station) -> Option<Geometry> {
        if self.known || self.asked.is_some_and(|t| t.elapsed() < Duration::from_secs(5)) {
            return None;
        }
        self.asked = Some(Instant::now());
        match station
            .get_params(&[], Duration::from_secs(1))
            .map_err(|e| format!("{e:#}"))
            .and_then(|r| Geometry::from_params(&r.values))
        {
            Ok(g) => {
                self.known = true;
                Some(g)
            }
            Err(e) => {
                warn!("no vehicle geometry yet: {e}");
                None
            }
        }
    }

    /// The agent went: ask again when it is back.
    pub fn reset(&mut self) {
        *self = GeometryWatch::default();
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}
