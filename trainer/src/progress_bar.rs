//! Progress bars with steps/s for long work (hidden when not asked for, e.g. in tests).

use indicatif::{ProgressBar, ProgressStyle};

pub fn bar(total: u64, visible: bool) -> ProgressBar {
    if !visible {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {msg}").expect("valid template").progress_chars("=> "),
    );
    bar
}
