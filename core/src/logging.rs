//! The binaries' log output: library code logs through `tracing`; `prep` and `train` install this plain
//! subscriber, which writes `prep: message` (and `prep: warning: …`) lines to stderr for deltavla's own
//! crates only, so dependencies' log records do not reach the user.

use std::fmt;

use tracing::{Event, Level, Subscriber};
use tracing_subscriber::filter::Targets;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;

/// How much a binary says: `-q` warnings only, default progress notes, `-v` debug, `-vv` everything.
pub fn level(verbose: u8, quiet: bool) -> Level {
    match (quiet, verbose) {
        (true, _) => Level::WARN,
        (false, 0) => Level::INFO,
        (false, 1) => Level::DEBUG,
        (false, _) => Level::TRACE,
    }
}

/// Installs the stderr subscriber for `binary` (`prep`, `train`) at `level`. A second call does nothing.
pub fn init(binary: &'static str, level: Level) {
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::Layer;
    let lines = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .event_format(PlainLines { binary })
        .with_filter(Targets::new().with_target("deltavla", level));
    let _ = tracing::subscriber::set_global_default(tracing_subscriber::registry().with(lines));
}

/// `binary: [warning: |error: |debug: ]message`.
struct PlainLines {
    binary: &'static str,
}

impl<S, N> FormatEvent<S, N> for PlainLines
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        context: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> fmt::Result {
        write!(writer, "{}: ", self.binary)?;
        match *event.metadata().level() {
            Level::ERROR => write!(writer, "error: ")?,
            Level::WARN => write!(writer, "warning: ")?,
            Level::DEBUG | Level::TRACE => write!(writer, "debug: ")?,
            Level::INFO => {}
        }
        context
            .field_format()
            .format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}
