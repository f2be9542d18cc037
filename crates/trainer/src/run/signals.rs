//! Stop requests from outside a training run. Ctrl-C (SIGINT) and SIGTERM both ask the run to
//! save a checkpoint and stop. SIGTERM is what Slurm, Docker and Kubernetes send before they
//! kill a job. The run stops after the current step, or at once during validation
//! (`TrainOptions::interrupt`). A second request exits at once, without a checkpoint.
//!
//! The exit status tells which signal came first, as a shell reports it (128 + the signal's
//! number): 130 after SIGINT, 143 after SIGTERM. On Windows only Ctrl-C is caught.
//!
//! On Unix the handler itself only records the signal in two atomics (all a signal handler may
//! safely do); a watcher thread, polling every 20 ms, sets the run's flag, prints the message
//! and, on a second signal, exits.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, Ordering};

/// The exit status after an interruption that no signal caused (`--stop-after-steps`) or
/// after SIGINT.
pub const EXIT_INTERRUPTED: u8 = 130;
/// The exit status after SIGTERM.
pub const EXIT_TERMINATED: u8 = 143;

/// POSIX numbers (the same on Linux, macOS and the BSDs); on Windows `SIGINT` stands for
/// Ctrl-C.
#[cfg(not(unix))]
const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;

/// The first signal received (0: none yet) and how many were.
static FIRST: AtomicI32 = AtomicI32::new(0);
static COUNT: AtomicU32 = AtomicU32::new(0);

#[cfg(unix)]
extern "C" fn record(signal: std::ffi::c_int) {
    let _ = FIRST.compare_exchange(0, signal, Ordering::SeqCst, Ordering::SeqCst);
    COUNT.fetch_add(1, Ordering::SeqCst);
}

/// The installed listener.
pub struct StopSignals;

impl StopSignals {
    /// Sets `flag` on the first SIGINT or SIGTERM (with a message on stderr) and exits the
    /// process on the second.
    #[cfg(unix)]
    pub fn install(flag: Arc<AtomicBool>) -> std::io::Result<Self> {
        use nix::sys::signal::{SaFlags, SigAction, SigHandler, SigSet, Signal, sigaction};
        let action = SigAction::new(SigHandler::Handler(record), SaFlags::SA_RESTART, SigSet::empty());
        for signal in [Signal::SIGINT, Signal::SIGTERM] {
            // SAFETY: `record` only touches atomics, which is async-signal-safe.
            unsafe { sigaction(signal, &action) }.map_err(std::io::Error::from)?;
        }
        std::thread::Builder::new().name("stop-signals".into()).spawn(move || {
            let mut announced = false;
            loop {
                std::thread::sleep(std::time::Duration::from_millis(20));
                let (count, first) = (COUNT.load(Ordering::SeqCst), FIRST.load(Ordering::SeqCst));
                let name = if first == SIGTERM { "SIGTERM" } else { "interrupt" };
                if count >= 2 {
                    eprintln!("\nsecond {name}: exiting without a checkpoint");
                    std::process::exit(128 + first);
                }
                if count == 1 && !announced {
                    announced = true;
                    flag.store(true, Ordering::SeqCst);
                    eprintln!("\n{name}: saving a checkpoint after the current step (again to quit now)");
                }
            }
        })?;
        Ok(Self)
    }

    /// Ctrl-C only.
    #[cfg(not(unix))]
    pub fn install(flag: Arc<AtomicBool>) -> std::io::Result<Self> {
        ctrlc::set_handler(move || {
            let _ = FIRST.compare_exchange(0, SIGINT, Ordering::SeqCst, Ordering::SeqCst);
            if flag.swap(true, Ordering::SeqCst) {
                eprintln!("\nsecond interrupt: exiting without a checkpoint");
                std::process::exit(EXIT_INTERRUPTED as i32);
            }
            eprintln!("\ninterrupt: saving a checkpoint after the current step (Ctrl-C again to quit now)");
        })
        .map_err(std::io::Error::other)?;
        Ok(Self)
    }

    /// The exit status of a run that stopped on request: [`EXIT_TERMINATED`] after SIGTERM,
    /// otherwise [`EXIT_INTERRUPTED`].
    pub fn exit_status(&self) -> u8 {
        match FIRST.load(Ordering::SeqCst) {
            SIGTERM => EXIT_TERMINATED,
            _ => EXIT_INTERRUPTED,
        }
    }
}
