//! The processes' logs: `tracing` events on standard error, as text (the default) or as
//! JSON lines (one object per event: `timestamp`, `level`, `target`, `fields`, and the
//! spans it happened in), filtered by `RUST_LOG`.
//!
//! Without `RUST_LOG` aerotouch's own events are shown from `info` and everything else
//! (Zenoh, Rerun) from `warn`. `RUST_LOG` takes `tracing-subscriber`'s directives, e.g.
//! `RUST_LOG=debug`, `RUST_LOG=aerotouch_onboard=debug,zenoh=info`. A `RUST_LOG` that does
//! not parse is reported and the default used instead. `AEROTOUCH_LOG_FORMAT=json` asks
//! for JSON lines as the binaries' `--log-json` does (the demo sets it for the processes
//! it starts, so their logs come out in its own format).

use std::io::IsTerminal;
use std::sync::OnceLock;
use tracing_subscriber::EnvFilter;

/// aerotouch's crates from `info`, the rest from `warn`; Zenoh's access control from
/// `error` (over QUIC it warns at every link that its interface rules may misapply, and our
/// rules name no interface).
pub const DEFAULT_FILTER: &str = "warn,aerotouch_onboard=info,aerotouch_ground=info,aerotouch_sim=info,\
     aerotouch_link=info,aerotouch_viz=info,aerotouch_control=info,\
     zenoh::net::routing::interceptor::access_control=error";

/// How events are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogFormat {
    /// One readable line per event (colour only on a terminal).
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

impl LogFormat {
    pub fn json(json: bool) -> Self {
        if json {
            LogFormat::Json
        } else {
            LogFormat::Text
        }
    }
}

/// The filter `RUST_LOG` asks for, or the default with the reason it was not used.
pub fn filter_from(rust_log: Option<&str>) -> (EnvFilter, Option<String>) {
    match rust_log.map(str::trim).filter(|s| !s.is_empty()) {
        None => (EnvFilter::new(DEFAULT_FILTER), None),
        Some(text) => match EnvFilter::try_new(text) {
            Ok(f) => (f, None),
            Err(e) => (
                EnvFilter::new(DEFAULT_FILTER),
                Some(format!(
                    "RUST_LOG={text:?} does not parse ({e}); using {DEFAULT_FILTER:?}"
                )),
            ),
        },
    }
}

/// The environment variable that asks for JSON lines (`json`) or text (`text`).
pub const FORMAT_ENV: &str = "AEROTOUCH_LOG_FORMAT";

static FORMAT: OnceLock<LogFormat> = OnceLock::new();

/// The format this process logs in (text until [`init`]).
pub fn format() -> LogFormat {
    FORMAT.get().copied().unwrap_or_default()
}

/// The value of [`FORMAT_ENV`] that gives `format`.
pub fn format_env_value(format: LogFormat) -> &'static str {
    match format {
        LogFormat::Text => "text",
        LogFormat::Json => "json",
    }
}

/// Installs the process's subscriber (once; a second call changes nothing). `format` is
/// the command line's; [`FORMAT_ENV`]`=json` turns JSON on as well.
pub fn init(format: LogFormat) {
    let from_env = std::env::var(FORMAT_ENV).is_ok_and(|v| v.trim().eq_ignore_ascii_case("json"));
    let format = if from_env { LogFormat::Json } else { format };
    let _ = FORMAT.set(format);
    let rust_log = std::env::var("RUST_LOG").ok();
    let (filter, problem) = filter_from(rust_log.as_deref());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(true);
    let installed = match format {
        LogFormat::Text => builder.with_ansi(std::io::stderr().is_terminal()).try_init().is_ok(),
        LogFormat::Json => builder
            .json()
            .with_current_span(true)
            .with_span_list(false)
            .try_init()
            .is_ok(),
    };
    if let (true, Some(problem)) = (installed, problem) {
        tracing::warn!("{problem}");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_rust_log_falls_back_to_the_default_with_a_reason() {
        let (_, problem) = filter_from(Some("aerotouch_onboard=loud"));
        let problem = problem.expect("refused");
        assert!(problem.contains("aerotouch_onboard=loud"), "{problem}");
        assert!(filter_from(Some("debug")).1.is_none());
        assert!(filter_from(None).1.is_none());
        assert!(filter_from(Some("  ")).1.is_none());
        assert_eq!(
            filter_from(None).0.to_string(),
            EnvFilter::new(DEFAULT_FILTER).to_string()
        );
    }
}
