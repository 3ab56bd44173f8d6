//! The daemon's shared stop state and its signal thread: SIGTERM, a first SIGINT, and
//! SIGQUIT, SIGUSR1 and SIGUSR2 (whose default action would kill the process with the
//! actuator still driving) request a safe stop; a second SIGINT stops at once; SIGHUP
//! reopens the deadline-miss log. [`block_stop_signals`] is the first thing the command
//! line does, so a signal between exec and the signal thread waits, blocked, and is then
//! a stop, never the default action; only the signal thread takes them.
//!
//! Invariant: a stop request reaches the servo (a flag it reads every tick) and the
//! optimizer (its cancel flag, read before every rollout, and an unpark) at once.

use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU32, AtomicU8, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::{JoinHandle, Thread};

/// Stop request levels.
pub const RUN: u8 = 0;
/// SIGTERM / first SIGINT / a failure elsewhere: stop safely, flush, exit.
pub const STOP: u8 = 1;
/// Second SIGINT: stop safely now, exit without waiting for the logger.
pub const STOP_NOW: u8 = 2;

/// What the daemon's threads share.
#[derive(Debug, Default)]
pub struct StopState {
    /// [`RUN`], [`STOP`] or [`STOP_NOW`].
    pub stop: AtomicU8,
    /// SIGHUP: reopen the deadline-miss log.
    pub reopen: AtomicBool,
    /// Finish the logger without draining (second SIGINT).
    pub abort: AtomicBool,
    /// An output could not be written: the stop that follows is its doing.
    pub output_failed: AtomicBool,
    /// The signal that asked for the stop (0: none).
    pub signal: AtomicI32,
    /// Stop signals received so far: a linger ends at the next one.
    pub signals: AtomicU32,
    /// A thread panicked (the panic hook's doing): the stop that follows is an internal
    /// error, whatever else asked for it.
    pub panicked: AtomicBool,
    optimizer: OnceLock<(Arc<AtomicBool>, Arc<OnceLock<Thread>>)>,
}

impl StopState {
    /// Requests a safe stop (idempotent; a stronger request is never weakened).
    pub fn request_stop(&self) {
        let _ = self
            .stop
            .compare_exchange(RUN, STOP, Ordering::Relaxed, Ordering::Relaxed);
        self.cancel_optimizer();
    }

    /// Requests a safe stop because an output could not be written.
    pub fn request_output_stop(&self) {
        self.output_failed.store(true, Ordering::Relaxed);
        self.request_stop();
    }

    /// Requests a safe stop because a thread panicked.
    pub fn request_internal_stop(&self) {
        self.panicked.store(true, Ordering::Relaxed);
        self.request_stop();
    }

    /// Why the servo stops once [`Self::stopping`] says so.
    pub fn stop_reason(&self) -> crate::events::StopReason {
        if self.panicked.load(Ordering::Relaxed) {
            crate::events::StopReason::Internal("a thread panicked")
        } else if self.output_failed.load(Ordering::Relaxed) {
            crate::events::StopReason::Output
        } else {
            crate::events::StopReason::Signal(signal_name(self.signal.load(Ordering::Relaxed)))
        }
    }

    /// Whether a stop was requested.
    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed) != RUN
    }

    /// Registers the optimizer's cancel flag and thread slot.
    pub fn set_optimizer(&self, cancel: Arc<AtomicBool>, thread: Arc<OnceLock<Thread>>) {
        let _ = self.optimizer.set((cancel, thread));
        if self.stopping() {
            self.cancel_optimizer();
        }
    }

    /// Cancels the optimizer's search and wakes it.
    pub fn cancel_optimizer(&self) {
        if let Some((cancel, thread)) = self.optimizer.get() {
            cancel.store(true, Ordering::Relaxed);
            if let Some(t) = thread.get() {
                t.unpark();
            }
        }
    }

    fn on_signal(&self, sig: i32) {
        use signal_hook::consts::{SIGHUP, SIGINT};
        if sig != SIGHUP {
            let _ = self
                .signal
                .compare_exchange(0, sig, Ordering::Relaxed, Ordering::Relaxed);
            self.signals.fetch_add(1, Ordering::Relaxed);
        }
        match sig {
            SIGHUP => self.reopen.store(true, Ordering::Relaxed),
            SIGINT if self.stopping() => {
                self.stop.store(STOP_NOW, Ordering::Relaxed);
                self.abort.store(true, Ordering::Relaxed);
                self.cancel_optimizer();
            }
            _ => self.request_stop(),
        }
    }
}

/// The name of a stop signal, for the stop reason.
fn signal_name(sig: i32) -> &'static str {
    use signal_hook::consts::{SIGINT, SIGQUIT, SIGTERM, SIGUSR1, SIGUSR2};
    match sig {
        SIGTERM => "SIGTERM",
        SIGINT => "SIGINT",
        SIGQUIT => "SIGQUIT",
        SIGUSR1 => "SIGUSR1",
        SIGUSR2 => "SIGUSR2",
        // A stop asked for by the daemon itself (a dead thread) or its embedder.
        _ => "stop request",
    }
}

/// The signals that stop the daemon (and SIGHUP, which it handles).
const HANDLED: [i32; 6] = [
    libc::SIGTERM,
    libc::SIGINT,
    libc::SIGHUP,
    libc::SIGQUIT,
    libc::SIGUSR1,
    libc::SIGUSR2,
];

fn handled_set() -> libc::sigset_t {
    // SAFETY: sigemptyset/sigaddset initialise and fill a set on our stack.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        for s in HANDLED {
            libc::sigaddset(&mut set, s);
        }
        set
    }
}

/// The stop signals blocked in the calling thread, until [`Blocked::restore`].
#[derive(Debug)]
#[must_use]
pub struct Blocked(());

impl Blocked {
    /// Unblocks the stop signals again: one that waited is delivered now, with its usual
    /// action where nothing handles it (a subcommand other than `run` ends as it always
    /// did). Unblocked, not put back as found: the binary blocks them once more at load.
    pub fn restore(self) {
        unblock_stop_signals();
    }
}

/// Blocks the stop signals in the calling thread and every thread it starts from now
/// on: until a [`SignalThread`] takes them, they wait instead of killing the process.
pub fn block_stop_signals() -> Blocked {
    let set = handled_set();
    // SAFETY: pthread_sigmask with a valid set; the old mask is not wanted.
    unsafe {
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
    }
    Blocked(())
}

fn unblock_stop_signals() {
    let set = handled_set();
    // SAFETY: as above.
    unsafe {
        libc::pthread_sigmask(libc::SIG_UNBLOCK, &set, std::ptr::null_mut());
    }
}

/// The signal thread; [`SignalThread::close`] ends it.
pub struct SignalThread {
    /// The state the signals act on.
    pub shared: Arc<StopState>,
    handle: signal_hook::iterator::Handle,
    thread: Option<JoinHandle<()>>,
}

impl SignalThread {
    /// Installs the handlers and starts the thread.
    pub fn install() -> std::io::Result<Self> {
        let mut signals = signal_hook::iterator::Signals::new(HANDLED)?;
        let handle = signals.handle();
        let shared = Arc::new(StopState::default());
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name("evompc-signals".into())
            .spawn(move || {
                // The one thread that takes them: a signal that waited, blocked, since
                // exec arrives here now, and the servo is never interrupted by one.
                unblock_stop_signals();
                for sig in signals.forever() {
                    s.on_signal(sig);
                }
            })?;
        Ok(SignalThread {
            shared,
            handle,
            thread: Some(thread),
        })
    }

    /// Uninstalls the handlers and joins the thread.
    pub fn close(mut self) {
        self.handle.close();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
