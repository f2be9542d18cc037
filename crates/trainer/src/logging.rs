//! The binaries' log: one `tracing` subscriber, installed by every binary's `main`
//! ([`init`]), that prints on stderr what our crates and the libraries under them (wgpu, naga,
//! cubecl, Burn, which log through the `log` crate) report, filtered by `RUST_LOG`.
//!
//! `RUST_LOG` takes `LEVEL` and `TARGET=LEVEL` directives separated by commas (`debug`,
//! `warn,infer=debug`, `wgpu_hal=info`); a target matches itself and its modules. Without it the
//! default is [`DEFAULT_FILTER`]: `info` for everything, which the GPU stack rarely uses. Span
//! and field filters (`[span]`, `{field}`) are not supported: they need `env-filter`, whose
//! regular-expression features would rebuild Burn (see the workspace's `Cargo.toml`). An
//! unreadable `RUST_LOG` is reported once and the default used, never a failure.
//!
//! Lines are plain (`warning wgpu_hal::vulkan: …`): no colour, no timestamp, so they read the
//! same in a terminal, a Slurm log or a CI job. The progress bars and the result lines of the
//! binaries are not log events: they are drawn on a terminal and printed as plain lines off one,
//! as before.

use std::fmt;
use std::str::FromStr;

use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_log::{AsLog, NormalizeEvent};
use tracing_subscriber::filter::{LevelFilter, Targets};
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::prelude::*;
use tracing_subscriber::registry::LookupSpan;

/// The filter without `RUST_LOG`: `info`, except cubecl's autotuner, which on a GPU says `info`
/// once per new tensor shape (dozens of lines at a run's start; `RUST_LOG=cubecl_runtime=info`
/// shows them).
pub const DEFAULT_FILTER: &str = "info,cubecl_runtime::tune=warn";

/// The filter `RUST_LOG` (or its absence) asks for, and what went wrong reading it.
pub fn filter_from(rust_log: Option<&str>) -> (Targets, Option<String>) {
    let default = || Targets::from_str(DEFAULT_FILTER).expect("a valid filter");
    match rust_log.map(str::trim).filter(|s| !s.is_empty()) {
        None => (default(), None),
        Some(text) => match Targets::from_str(text) {
            Ok(t) => (t, None),
            Err(e) => (
                default(),
                Some(format!(
                    "RUST_LOG=`{text}` is not a filter this build reads ({e}): `LEVEL` or `TARGET=LEVEL` \
                     directives separated by commas; using the default, `{DEFAULT_FILTER}`"
                )),
            ),
        },
    }
}

/// Installs the subscriber and the `log` bridge. Called once, first thing in `main`; a second
/// call (or a subscriber installed by a host program) is left as it was.
pub fn init() {
    let (filter, problem) = filter_from(std::env::var("RUST_LOG").ok().as_deref());
    install(filter, std::io::stderr);
    if let Some(p) = problem {
        tracing::warn!("{p}");
    }
}

/// Installs the subscriber with `filter`, writing to `writer`, and the `log` bridge; false
/// where a subscriber was installed already.
fn install<W>(filter: Targets, writer: W) -> bool
where
    W: for<'w> MakeWriter<'w> + Send + Sync + 'static,
{
    let fmt = tracing_subscriber::fmt::layer().with_writer(writer).event_format(Plain);
    if tracing_subscriber::registry().with(filter).with(fmt).try_init().is_err() {
        return false;
    }
    // Records of the `log` crate become events of this subscriber; `log`'s own level gate is
    // set to the most verbose level the filter lets through, so nothing is formatted for nothing.
    let bridge: &'static tracing_log::LogTracer = Box::leak(Box::new(tracing_log::LogTracer::new()));
    if log::set_logger(bridge).is_ok() {
        log::set_max_level(LevelFilter::current().as_log());
    }
    true
}

/// `warning target: message key=value …`, one line per event, the `log` crate's records under
/// their own target (not `log`).
struct Plain;

impl<S, N> FormatEvent<S, N> for Plain
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(&self, _ctx: &FmtContext<'_, S, N>, mut w: Writer<'_>, event: &Event<'_>) -> fmt::Result {
        let normalized = event.normalized_metadata();
        let meta = normalized.as_ref().unwrap_or_else(|| event.metadata());
        let level = match *meta.level() {
            Level::ERROR => "error",
            Level::WARN => "warning",
            Level::INFO => "info",
            Level::DEBUG => "debug",
            Level::TRACE => "trace",
        };
        let mut fields = Fields::default();
        event.record(&mut fields);
        writeln!(w, "{level} {}: {}{}", meta.target(), fields.message, fields.rest)
    }
}

/// An event's message, then its other fields as ` key=value` (the bridge's `log.*` fields,
/// already shown as the target, left out).
#[derive(Default)]
struct Fields {
    message: String,
    rest: String,
}

impl Visit for Fields {
    fn record_debug(&mut self, field: &Field, value: &dyn fmt::Debug) {
        use std::fmt::Write as _;
        match field.name() {
            "message" => self.message = format!("{value:?}"),
            name if name.starts_with("log.") => {}
            name => {
                let _ = write!(self.rest, " {name}={value:?}");
            }
        }
    }

    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.message = value.to_string();
        } else {
            self.record_debug(field, &value);
        }
    }
}

#[cfg(test)]
mod tests {
    use tracing_subscriber::layer::Filter;

    use super::*;

    fn enabled(t: &Targets, target: &str, level: Level) -> bool {
        t.would_enable(target, &level)
    }

    /// A writer into a shared buffer, for reading back what the subscriber printed.
    #[derive(Clone, Default)]
    struct Buffer(std::sync::Arc<std::sync::Mutex<Vec<u8>>>);

    impl std::io::Write for Buffer {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl<'w> MakeWriter<'w> for Buffer {
        type Writer = Buffer;
        fn make_writer(&'w self) -> Buffer {
            self.clone()
        }
    }

    /// The `log` crate's records (what wgpu, naga and cubecl use) come out under their own
    /// target and are filtered by it, as our own `tracing` events are.
    #[test]
    fn log_records_and_tracing_events_reach_the_subscriber_filtered() {
        let buf = Buffer::default();
        let (filter, _) = filter_from(Some("warn,wgpu_hal=info,trainer=debug"));
        assert!(install(filter, buf.clone()), "the first subscriber of this process");
        log::info!(target: "wgpu_hal::vulkan::instance", "adapter {}", "llvmpipe");
        log::debug!(target: "wgpu_hal", "too verbose");
        log::info!(target: "naga::front", "below naga's warn");
        log::warn!(target: "naga::front", "naga warns");
        tracing::debug!(steps = 3, "ours");
        let text = String::from_utf8(buf.0.lock().unwrap().clone()).unwrap();
        assert_eq!(
            text,
            "info wgpu_hal::vulkan::instance: adapter llvmpipe\nwarning naga::front: naga warns\n\
             debug trainer::logging::tests: ours steps=3\n"
        );
    }

    #[test]
    fn rust_log_directives_and_a_bad_one() {
        let (t, problem) = filter_from(None);
        assert!(
            problem.is_none() && enabled(&t, "wgpu_hal::vulkan", Level::INFO) && !enabled(&t, "infer", Level::DEBUG)
        );
        assert!(!enabled(&t, "cubecl_runtime::tune::tuner", Level::INFO) && enabled(&t, "cubecl_runtime", Level::INFO));
        let (t, _) = filter_from(Some("warn,infer=debug"));
        assert!(enabled(&t, "infer::checkpoint", Level::DEBUG), "a target covers its modules");
        assert!(!enabled(&t, "wgpu_core", Level::INFO) && enabled(&t, "wgpu_core", Level::WARN));
        assert_eq!(Filter::<tracing_subscriber::Registry>::max_level_hint(&t), Some(LevelFilter::DEBUG));
        let (t, problem) = filter_from(Some("infer=loud"));
        assert!(problem.unwrap().contains("RUST_LOG=`infer=loud`"));
        assert!(enabled(&t, "x", Level::INFO), "the default instead");
    }
}
