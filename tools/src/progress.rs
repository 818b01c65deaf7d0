//! Progress display for long work (indicatif, on stderr; hidden when stderr is not a terminal,
//! so logs, pipes and the tests' captured output stay clean): a bar for loops over frames, a
//! spinner with the elapsed time for one job of a few long steps, and the "starting ..." lines
//! of `dprompt bench`.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::time::Duration;

/// A bar over `len` frames labelled `what` ("eval NYUv2"), with rate and time left.
pub fn frames_bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} frames, {per_sec}, eta {eta}")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}

/// A spinner with the elapsed time for one job whose steps have no count ("loading weights",
/// "running the model"): `set_message` names the step running. Ticks by itself, so it moves
/// while a step blocks. `show: false` (a `--quiet` flag) hides it from the start.
pub fn steps_spinner(what: &str, show: bool) -> ProgressBar {
    let target = if show {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let bar = ProgressBar::with_draw_target(None, target);
    if let Ok(style) = ProgressStyle::with_template("{spinner} {msg} ({elapsed})") {
        bar.set_style(style);
    }
    bar.set_message(what.to_string());
    bar.enable_steady_tick(Duration::from_millis(120));
    bar
}

/// Runs `f` under a [`steps_spinner`] labelled `what`, cleared when `f` returns.
pub fn with_spinner<T>(what: &str, show: bool, f: impl FnOnce() -> T) -> T {
    let bar = steps_spinner(what, show);
    let out = f();
    bar.finish_and_clear();
    out
}

/// Says on stderr that a silent step of a benchmark starts ("building weights..."), so a
/// person watching sees what runs; stdout keeps the report alone.
pub fn starting(what: &str) {
    eprintln!("{what}...");
}
