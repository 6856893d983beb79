//! Progress for long work: a bar on a terminal, plain lines (every 10%) otherwise.

use std::io::IsTerminal;
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressStyle};

pub struct Progress {
    bar: Option<ProgressBar>,
    last: Mutex<(String, u64)>,
}

impl Progress {
    pub fn new() -> Progress {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(1);
            bar.set_style(
                ProgressStyle::with_template("{msg:>18} [{bar:40}] {pos}/{len} {elapsed}")
                    .unwrap()
                    .progress_chars("=> "),
            );
            bar
        });
        Progress {
            bar,
            last: Mutex::new((String::new(), u64::MAX)),
        }
    }

    /// `stage` names the stage (a new one prints a line); `message` is what to show.
    pub fn update(&self, stage: &str, message: &str, done: u64, total: u64) {
        if let Some(bar) = &self.bar {
            bar.set_message(message.to_string());
            bar.set_length(total.max(1));
            bar.set_position(done);
            return;
        }
        let decile = (done * 10).checked_div(total).unwrap_or(10);
        let mut last = self.last.lock().unwrap();
        if last.0 != stage || last.1 != decile {
            *last = (stage.to_string(), decile);
            eprintln!("{message}: {done}/{total}");
        }
    }

    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
