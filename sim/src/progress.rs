//! Progress on stderr: a redrawn bar on a terminal, one line per finished run otherwise
//! (so CI logs stay readable).

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

#[derive(Debug)]
struct State {
    fractions: Vec<f64>,
    labels: Vec<String>,
    finished: usize,
    last_draw: Option<Instant>,
}

#[derive(Debug)]
pub struct Progress {
    state: Mutex<State>,
    tty: bool,
    quiet: bool,
    started: Instant,
}

impl Progress {
    pub fn new(labels: Vec<String>, quiet: bool) -> Self {
        Progress {
            state: Mutex::new(State {
                fractions: vec![0.0; labels.len()],
                labels,
                finished: 0,
                last_draw: None,
            }),
            tty: std::io::stderr().is_terminal(),
            quiet,
            started: Instant::now(),
        }
    }

    /// Run `i` is `fraction` done.
    pub fn update(&self, i: usize, fraction: f64) {
        if self.quiet || !self.tty {
            return;
        }
        let Ok(mut s) = self.state.lock() else { return };
        s.fractions[i] = fraction;
        if s.last_draw.is_some_and(|t| t.elapsed() < Duration::from_millis(100)) {
            return;
        }
        s.last_draw = Some(Instant::now());
        let total = s.fractions.iter().sum::<f64>() / s.fractions.len().max(1) as f64;
        let filled = (total * 30.0).round() as usize;
        let _ = write!(
            std::io::stderr(),
            "\r[{}{}] {:3.0}%  {}/{} runs  {:.1} s",
            "#".repeat(filled),
            "-".repeat(30 - filled.min(30)),
            total * 100.0,
            s.finished,
            s.fractions.len(),
            self.started.elapsed().as_secs_f64()
        );
    }

    /// Run `i` finished with a one-line summary.
    pub fn finished(&self, i: usize, summary: &str) {
        let Ok(mut s) = self.state.lock() else { return };
        s.fractions[i] = 1.0;
        s.finished += 1;
        if self.quiet {
            return;
        }
        let mut err = std::io::stderr();
        if self.tty {
            let _ = write!(err, "\r\x1b[2K");
        }
        let _ = writeln!(
            err,
            "  [{}/{}] {}: {}",
            s.finished,
            s.fractions.len(),
            s.labels[i],
            summary
        );
    }
}
