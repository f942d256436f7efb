//! Stage timings from `tracing` spans. The model opens a `trace`-level span per stage (target
//! [`STAGE`]: `encoder`, `convLast1`, ...) and the trainer one per phase (target [`PHASE`]:
//! `forward`, `backward`, `adam`); [`span_times`] runs a closure under a subscriber that records how
//! long each such span was open, in the order they closed. With no such subscriber the spans are
//! disabled call sites, so the hot path carries no timers of its own.

use std::sync::{Arc, Mutex};
use std::time::Instant;
use tracing::span;
use tracing_subscriber::filter::filter_fn;
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
use tracing_subscriber::registry::LookupSpan;

/// Target of the forward pass's stage spans.
pub const STAGE: &str = "overlapd::stage";
/// Target of a training step's phase spans.
pub const PHASE: &str = "overlapd::phase";

type Times = Arc<Mutex<Vec<(&'static str, f64)>>>;

struct Timing(Times);
struct Opened(Instant);

impl<S: tracing::Subscriber + for<'a> LookupSpan<'a>> Layer<S> for Timing {
    fn on_new_span(&self, _: &span::Attributes<'_>, id: &span::Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(id) {
            span.extensions_mut().insert(Opened(Instant::now()));
        }
    }

    fn on_close(&self, id: span::Id, ctx: Context<'_, S>) {
        if let Some(span) = ctx.span(&id) {
            if let Some(Opened(t)) = span.extensions().get::<Opened>() {
                self.0.lock().unwrap_or_else(|e| e.into_inner()).push((span.name(), t.elapsed().as_secs_f64() * 1e3));
            }
        }
    }
}

/// Runs `f` on this thread with the spans of `target` timed: `(f's result, [(span, ms)])`.
pub fn span_times<R>(target: &'static str, f: impl FnOnce() -> R) -> (R, Vec<(&'static str, f64)>) {
    let times: Times = Arc::default();
    let layer = Timing(times.clone()).with_filter(filter_fn(move |m| m.target() == target));
    let r = tracing::subscriber::with_default(tracing_subscriber::registry().with(layer), f);
    let out = std::mem::take(&mut *times.lock().unwrap_or_else(|e| e.into_inner()));
    (r, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spans_of_the_target_are_timed_in_order() {
        let ((), t) = span_times(STAGE, || {
            {
                let _a = tracing::trace_span!(target: STAGE, "first").entered();
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            let _other = tracing::trace_span!(target: PHASE, "not timed").entered();
            let _b = tracing::trace_span!(target: STAGE, "second").entered();
        });
        assert_eq!(t.iter().map(|x| x.0).collect::<Vec<_>>(), ["first", "second"]);
        assert!(t[0].1 >= 19.0, "{t:?}");
    }
}
