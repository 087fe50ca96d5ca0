//! The force loop's frequency response from sine runs: the true force and f_d fitted at
//! the sine's frequency over whole periods (a one-bin discrete Fourier transform of each,
//! means removed), gain |F/F_d| and phase arg(F/F_d); the −3 dB bandwidth of a sweep; and
//! a sine run's true-force error split into the loop's response at f_d's own frequency and
//! the rest.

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
    let window: Vec<&TraceRow> = rows
        .iter()
        .filter(|r| r.control.time_s >= start_s && r.control.time_s < end_s)
        .collect();
    if window.is_empty() {
        return None;
    }
    let n = window.len() as f64;
    let mean = |f: &dyn Fn(&TraceRow) -> f64| window.iter().map(|r| f(r)).sum::<f64>() / n;
    let (f_mean, d_mean) = (mean(&|r| r.truth.force_n), mean(&|r| r.control.f_d_n));
    let w = 2.0 * PI * frequency_hz;
    let bin = |f: &dyn Fn(&TraceRow) -> f64, m: f64| {
        window.iter().fold((0.0, 0.0), |(re, im), r| {
            let (s, c) = (w * r.control.time_s).sin_cos();
            (re + (f(r) - m) * c, im - (f(r) - m) * s)
        })
    };
    let (fr, fi) = bin(&|r| r.truth.force_n, f_mean);
    let (dr, di) = bin(&|r| r.control.f_d_n, d_mean);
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

/// Where a sine run's true-force error lies: e_f = f_d − f split into the part at f_d's
/// own frequency (f_d minus the mean and the sinusoid fitted to f there: the loop's gain and
/// phase) and the rest (f minus that fit: what the loop adds on its own), each as a mean
/// |·| like μ, and the share of the rest's variance between `band_hz`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorSplit {
    pub at_profile: ResponsePoint,
    /// Mean |f_d − fit| over the window, N.
    pub mu_profile_n: f64,
    /// Mean |f − fit| over the window, N.
    pub mu_rest_n: f64,
    /// The share of the rest's variance in `band_hz` (0–1), on the window's own
    /// frequency grid (k/T).
    pub rest_band_share: f64,
    pub band_hz: (f64, f64),
}

/// Splits the error of the rows with `start_s ≤ t < end_s` (uniformly sampled) at
/// `frequency_hz`; `None` where [`fit`] has none.
pub fn split_error(
    rows: &[TraceRow],
    frequency_hz: f64,
    start_s: f64,
    end_s: f64,
    band_hz: (f64, f64),
) -> Option<ErrorSplit> {
    let at_profile = fit(rows, frequency_hz, start_s, end_s)?;
    let window: Vec<&TraceRow> = rows
        .iter()
        .filter(|r| r.control.time_s >= start_s && r.control.time_s < end_s)
        .collect();
    let n = window.len() as f64;
    let w = 2.0 * PI * frequency_hz;
    // Least squares of f on [1, cos ωt, sin ωt] (the window need not hold whole periods).
    let basis = |t: f64| [1.0, (w * t).cos(), (w * t).sin()];
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Vector3::<f64>::zeros();
    for r in &window {
        let b = nalgebra::Vector3::from(basis(r.control.time_s));
        ata += b * b.transpose();
        atb += b * r.truth.force_n;
    }
    let c = ata.lu().solve(&atb)?;
    let fitted = |t: f64| nalgebra::Vector3::from(basis(t)).dot(&c);
    let rest: Vec<f64> = window
        .iter()
        .map(|r| r.truth.force_n - fitted(r.control.time_s))
        .collect();
    let mu_profile_n = window
        .iter()
        .map(|r| (r.control.f_d_n - fitted(r.control.time_s)).abs())
        .sum::<f64>()
        / n;
    let mu_rest_n = rest.iter().map(|x| x.abs()).sum::<f64>() / n;
    let mean_rest = rest.iter().sum::<f64>() / n;
    let variance = rest.iter().map(|x| (x - mean_rest).powi(2)).sum::<f64>();
    let span_s = window.last()?.control.time_s - window.first()?.control.time_s;
    let step_s = span_s / (n - 1.0).max(1.0);
    let length_s = span_s + step_s;
    // Parseval on the grid k/T: a one-sided bin k holds 2|R_k|²/N of Σ(x − x̄)².
    let k_lo = (band_hz.0 * length_s).ceil().max(1.0) as usize;
    let k_hi = (band_hz.1 * length_s).floor() as usize;
    let in_band: f64 = (k_lo..=k_hi)
        .map(|k| {
            let wk = 2.0 * PI * k as f64 / length_s;
            let (re, im) = window.iter().zip(&rest).fold((0.0, 0.0), |(re, im), (r, x)| {
                let (s, c) = (wk * (r.control.time_s - window[0].control.time_s)).sin_cos();
                (re + (x - mean_rest) * c, im - (x - mean_rest) * s)
            });
            2.0 * (re * re + im * im) / n
        })
        .sum();
    Some(ErrorSplit {
        at_profile,
        mu_profile_n,
        mu_rest_n,
        rest_band_share: if variance > 0.0 {
            (in_band / variance).min(1.0)
        } else {
            0.0
        },
        band_hz,
    })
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
    use crate::runner::TruthRow;
    use aerotouch_proto::message::ControlTelemetry;
    use aerotouch_proto::Mode;

    fn row(t_s: f64, f_d_n: f64, f_true_n: f64) -> TraceRow {
        TraceRow {
            control: ControlTelemetry {
                f_d_n,
                force_n: f_true_n,
                in_contact: true,
                features_fresh: true,
                ..ControlTelemetry::at_rest(t_s, Mode::Track)
            },
            truth: TruthRow {
                force_n: f_true_n,
                position_m: [0.0; 3],
                rpy_rad: [0.0; 3],
                joints_rad: [0.0; 2],
                tool_pitch_rad: 0.0,
                camera_depth_m: 0.0,
                penetration_m: 0.0,
                hull_clearance_m: 1.0,
            },
        }
    }

    /// A trace whose force is f_d at 0.9 gain and 10° lead plus a 1 Hz wobble: the split
    /// finds the gain, the phase, mean |·| of each part (2A/π for a sine of amplitude A) and
    /// puts the wobble inside 0.5–2 Hz and outside 2–5 Hz.
    #[test]
    fn splits_the_error_at_the_profile_frequency_from_the_rest() {
        let (f, lead) = (0.1, 10f64.to_radians());
        let w = 2.0 * PI * f;
        let rows: Vec<TraceRow> = (0..4000)
            .map(|k| {
                let t = k as f64 * 0.005;
                let f_d = 2.0 - (w * t).cos();
                let f_true = 2.0 - 0.9 * (w * t + lead).cos() + 0.05 * (2.0 * PI * t).sin();
                row(t, f_d, f_true)
            })
            .collect();
        let split = split_error(&rows, f, 0.0, 20.0, (0.5, 2.0)).expect("split");
        assert!((split.at_profile.gain - 0.9).abs() < 1e-3, "{split:?}");
        assert!((split.at_profile.phase_deg - 10.0).abs() < 0.1, "{split:?}");
        // |1 − 0.9·e^{j10°}| is the amplitude of the part at f_d's frequency.
        let amplitude = (1.0 - 0.9 * lead.cos()).hypot(0.9 * lead.sin());
        assert!((split.mu_profile_n - 2.0 * amplitude / PI).abs() < 1e-3, "{split:?}");
        assert!((split.mu_rest_n - 2.0 * 0.05 / PI).abs() < 1e-3, "{split:?}");
        assert!(split.rest_band_share > 0.99, "{split:?}");
        let outside = split_error(&rows, f, 0.0, 20.0, (2.0, 5.0)).expect("split");
        assert!(outside.rest_band_share < 0.01, "{outside:?}");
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
