//! Reading ahead while the model runs: [`read_ahead`] loads items on a reader thread into a
//! small bounded queue (`std::sync::mpsc::sync_channel`) and hands them, in order, to the
//! calling thread, which runs the predictors (they stay on the thread that built them). At
//! most `depth` loaded items wait in the queue, plus one being loaded, so memory stays bounded
//! whatever the dataset's size. [`Throughput`] is the frames-per-minute figure `eval` and
//! folder `infer` print.

use std::sync::mpsc::sync_channel;
use std::time::{Duration, Instant};

/// Items loaded ahead of the one being processed (`dprompt eval` and `infer`).
pub const READ_AHEAD: usize = 2;

/// Runs `load` on every item on a reader thread, at most `depth` results ahead of `consume`,
/// which gets them in `items`' order on the calling thread.
///
/// The first error stops both sides and is returned: an error of `load` reaches `consume`'s
/// side in its turn (the items before it are consumed first, as a sequential loop would),
/// and an error of `consume` makes the reader stop at its next send. A panic on the reader
/// thread is resumed on the caller's.
pub fn read_ahead<I, T, E>(
    items: Vec<I>,
    depth: usize,
    load: impl Fn(I) -> Result<T, E> + Send,
    mut consume: impl FnMut(T) -> Result<(), E>,
) -> Result<(), E>
where
    I: Send,
    T: Send,
    E: Send,
{
    let (tx, rx) = sync_channel::<Result<T, E>>(depth.max(1));
    std::thread::scope(|scope| {
        let reader = scope.spawn(move || {
            for item in items {
                let loaded = load(item);
                let failed = loaded.is_err();
                // A closed queue means the consumer stopped: nothing more to read.
                if tx.send(loaded).is_err() || failed {
                    break;
                }
            }
        });
        let mut outcome = Ok(());
        for loaded in rx.iter() {
            if let Err(e) = loaded.and_then(&mut consume) {
                outcome = Err(e);
                break;
            }
        }
        // Closing the queue unblocks a reader waiting to send.
        drop(rx);
        if let Err(panic) = reader.join() {
            std::panic::resume_unwind(panic);
        }
        outcome
    })
}

/// Frames processed over a wall-clock time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Throughput {
    pub frames: usize,
    pub seconds: f64,
}

impl Throughput {
    /// `frames` since `start`.
    pub fn since(start: Instant, frames: usize) -> Self {
        Self {
            frames,
            seconds: start.elapsed().as_secs_f64(),
        }
    }

    /// Frames per minute; `None` when nothing was processed or no time was measured.
    pub fn per_minute(&self) -> Option<f64> {
        (self.frames > 0 && self.seconds > 0.0).then(|| self.frames as f64 * 60.0 / self.seconds)
    }

    /// `12 frames in 3.4 s: 211.8 frames per minute` (or `no frame processed`).
    pub fn describe(&self) -> String {
        match self.per_minute() {
            Some(fpm) => format!(
                "{} frame{} in {:.1} s: {fpm:.1} frames per minute",
                self.frames,
                if self.frames == 1 { "" } else { "s" },
                self.seconds
            ),
            None => "no frame processed".into(),
        }
    }
}

/// How long `f` took, with its result.
pub fn timed<T>(f: impl FnOnce() -> T) -> (T, Duration) {
    let start = Instant::now();
    let out = f();
    (out, start.elapsed())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn items_arrive_in_order_and_the_queue_stays_bounded() {
        let loaded = AtomicUsize::new(0);
        let mut got = Vec::new();
        let mut max_ahead = 0;
        let r: Result<(), String> = read_ahead(
            (0..50).collect(),
            2,
            |i: usize| {
                loaded.fetch_add(1, Ordering::SeqCst);
                Ok(i * 10)
            },
            |v| {
                std::thread::sleep(Duration::from_millis(1));
                max_ahead = max_ahead.max(loaded.load(Ordering::SeqCst) - got.len());
                got.push(v);
                Ok(())
            },
        );
        assert_eq!(r, Ok(()));
        assert_eq!(got, (0..50).map(|i| i * 10).collect::<Vec<_>>());
        // The queue (2), the item being sent and the one being consumed.
        assert!(max_ahead <= 4, "{max_ahead} loaded ahead");
    }

    #[test]
    fn the_first_error_stops_both_sides() {
        let loaded = AtomicUsize::new(0);
        let mut got = Vec::new();
        let r = read_ahead(
            (0..100).collect(),
            2,
            |i: usize| {
                loaded.fetch_add(1, Ordering::SeqCst);
                if i == 5 {
                    Err(format!("bad {i}"))
                } else {
                    Ok(i)
                }
            },
            |v| {
                got.push(v);
                Ok(())
            },
        );
        assert_eq!(r, Err("bad 5".to_string()));
        assert_eq!(got, [0, 1, 2, 3, 4]);
        assert_eq!(
            loaded.load(Ordering::SeqCst),
            6,
            "nothing read past the error"
        );

        let loaded = AtomicUsize::new(0);
        let r = read_ahead(
            (0..100).collect(),
            2,
            |i: usize| {
                loaded.fetch_add(1, Ordering::SeqCst);
                Ok(i)
            },
            |v| if v == 3 { Err("stop") } else { Ok(()) },
        );
        assert_eq!(r, Err("stop"));
        assert!(
            loaded.load(Ordering::SeqCst) <= 3 + 4,
            "the reader stops soon"
        );
    }

    #[test]
    fn throughput_is_frames_per_minute() {
        let t = Throughput {
            frames: 30,
            seconds: 15.0,
        };
        assert_eq!(t.per_minute(), Some(120.0));
        assert!(t.describe().contains("120.0 frames per minute"));
        assert_eq!(Throughput::default().per_minute(), None);
    }
}
