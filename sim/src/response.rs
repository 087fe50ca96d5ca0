//! The force loop's frequency response from sine runs: the true force and f_d fitted at
//! the sine's frequency over whole periods (a one-bin discrete Fourier transform of each,
//! means removed), gain |F/F_d| and phase arg(F/F_d); and the −3 dB bandwidth of a sweep.

use crate::runner::{RunResult, TraceRow};
use std::f64::consts::PI;

/// One point of a frequency response.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResponsePoint {
    pub frequency_hz: f64,
    /// |F/F_d|.
    pub gain: f64,
    /// arg(F/F_d), degrees in (−180, 180].
    pub phase_deg: f64,
}

impl ResponsePoint {
    pub fn gain_db(&self) -> f64 {
        20.0 * self.gain.log10()
    }
}

/// Fits the rows with `start_s ≤ t < end_s` at `frequency_hz`: `None` without rows or
/// without any f_d at that frequency.
pub fn fit(rows: &[TraceRow], frequency_hz: f64, start_s: f64, end_s: f64) -> Option<ResponsePoint> {
    let window: Vec<&TraceRow> = rows.iter().filter(|r| r.t_s >= start_s && r.t_s < end_s).collect();
    if window.is_empty() {
        return None;
    }
    let n = window.len() as f64;
    let mean = |f: &dyn Fn(&TraceRow) -> f64| window.iter().map(|r| f(r)).sum::<f64>() / n;
    let (f_mean, d_mean) = (mean(&|r| r.f_true_n), mean(&|r| r.f_d_n));
    let w = 2.0 * PI * frequency_hz;
    let bin = |f: &dyn Fn(&TraceRow) -> f64, m: f64| {
        window.iter().fold((0.0, 0.0), |(re, im), r| {
            let (s, c) = (w * r.t_s).sin_cos();
            (re + (f(r) - m) * c, im - (f(r) - m) * s)
        })
    };
    let (fr, fi) = bin(&|r| r.f_true_n, f_mean);
    let (dr, di) = bin(&|r| r.f_d_n, d_mean);
    let d_abs = dr.hypot(di);
    if d_abs < 1e-9 * n {
        return None;
    }
    // F/D = (fr + i·fi)/(dr + i·di)
    let re = (fr * dr + fi * di) / (d_abs * d_abs);
    let im = (fi * dr - fr * di) / (d_abs * d_abs);
    Some(ResponsePoint {
        frequency_hz,
        gain: re.hypot(im),
        phase_deg: im.atan2(re).to_degrees(),
    })
}

/// The response of a sine run over its metric window (relative to its t0).
pub fn of_run(run: &RunResult, frequency_hz: f64, window: (f64, f64)) -> Option<ResponsePoint> {
    let t0 = run.t0_s?;
    fit(&run.trace, frequency_hz, t0 + window.0, t0 + window.1)
}

/// The lowest frequency at which the gain has fallen to −3 dB, interpolated in log
/// frequency between the sweep's points; `None` if it never does.
pub fn bandwidth_hz(points: &[ResponsePoint]) -> Option<f64> {
    first_crossing(points, |db| db <= -3.0, -3.0)
}

/// The lowest frequency at which the gain leaves ±3 dB (a resonance rises above +3 dB
/// before the gain falls): the band in which f follows f_d within 3 dB.
pub fn flat_band_hz(points: &[ResponsePoint]) -> Option<f64> {
    let up = first_crossing(points, |db| db >= 3.0, 3.0);
    let down = bandwidth_hz(points);
    match (up, down) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// The largest gain of the sweep.
pub fn peak(points: &[ResponsePoint]) -> Option<ResponsePoint> {
    points.iter().copied().max_by(|a, b| a.gain.total_cmp(&b.gain))
}

fn first_crossing(points: &[ResponsePoint], beyond: impl Fn(f64) -> bool, level_db: f64) -> Option<f64> {
    let mut sorted = points.to_vec();
    sorted.sort_by(|a, b| a.frequency_hz.total_cmp(&b.frequency_hz));
    if beyond(sorted.first()?.gain_db()) {
        return Some(sorted[0].frequency_hz);
    }
    sorted.windows(2).find_map(|p| {
        let (a, b) = (p[0], p[1]);
        beyond(b.gain_db()).then(|| {
            let x = (level_db - a.gain_db()) / (b.gain_db() - a.gain_db());
            (a.frequency_hz.ln() + x * (b.frequency_hz.ln() - a.frequency_hz.ln())).exp()
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerotouch_proto::Mode;

    fn row(t_s: f64, f_d_n: f64, f_true_n: f64) -> TraceRow {
        TraceRow {
            t_s,
            mode: Mode::Track,
            f_d_n,
            f_meas_n: f_true_n,
            f_true_n,
            s_z: None,
            s_z_d: 0.0,
            e_s_t: None,
            e_s_r: None,
            tool_pitch_deg: 0.0,
            p_d_m: [0.0; 3],
            p_m: [0.0; 3],
            euler_deg: [0.0; 3],
            theta_deg: [0.0; 2],
            thrust: 0.0,
            accel_cmd_mps2: [0.0; 3],
            disturbance_mps2: [0.0; 3],
            camera_depth_m: 0.0,
            penetration_m: 0.0,
            in_contact: true,
            features_fresh: true,
        }
    }

    /// A known gain and lag come back out; the bandwidth of a first-order lag is its
    /// corner frequency.
    #[test]
    fn fits_a_known_gain_and_phase() {
        let f = 0.5;
        let w = 2.0 * PI * f;
        let rows: Vec<TraceRow> = (0..4000)
            .map(|k| {
                let t = k as f64 * 0.005;
                row(t, 2.0 + 0.5 * (w * t).sin(), 1.0 + 0.35 * (w * t - 0.6).sin())
            })
            .collect();
        let p = fit(&rows, f, 0.0, 20.0).expect("fit");
        assert!((p.gain - 0.7).abs() < 1e-6, "{p:?}");
        assert!((p.phase_deg + 0.6f64.to_degrees()).abs() < 1e-4, "{p:?}");
        // G(jω) = 1/(1 + jω/ω_c) with ω_c = 2π·0.3 Hz.
        let points: Vec<ResponsePoint> = [0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0]
            .iter()
            .map(|&f| {
                let x = f / 0.3;
                ResponsePoint {
                    frequency_hz: f,
                    gain: 1.0 / (1.0 + x * x).sqrt(),
                    phase_deg: -x.atan().to_degrees(),
                }
            })
            .collect();
        let bw = bandwidth_hz(&points).expect("falls");
        assert!((bw - 0.3).abs() < 0.03, "{bw}");
        assert_eq!(bandwidth_hz(&points[..3]), None);
        assert_eq!(flat_band_hz(&points), bandwidth_hz(&points));
        // A resonance: +6 dB at 0.5 Hz leaves the ±3 dB band before the gain falls.
        let mut resonant = points.clone();
        resonant[4].gain = 2.0;
        let band = flat_band_hz(&resonant).expect("leaves the band");
        assert!(band > 0.2 && band < 0.5, "{band}");
        assert_eq!(peak(&resonant).map(|p| p.frequency_hz), Some(0.5));
    }
}
