//! The servo tick allocates nothing after start-up, and it never waits on the optimizer.
//! A counting global allocator counts allocations made by the thread that runs the ticks
//! (other threads — the optimizer, the event consumer — are free to allocate).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Duration;

use evompc::config::Config;
use evompc::daemon::events::Event;
use evompc::daemon::{assemble, mpc, rt};

struct Counting;

thread_local! {
    // Per thread, so tests running in parallel do not see each other's counts.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

fn bump() {
    if COUNTING.with(|c| c.get()) {
        COUNT.with(|n| n.set(n.get() + 1));
    }
}

fn count() -> u64 {
    COUNT.with(|n| n.get())
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn config(name: &str) -> Config {
    Config::load(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name),
    )
    .unwrap()
}

/// Runs `ticks` servo ticks of `name` on the real-time schedule with the optimizer thread
/// live (or stalled) and an event consumer draining; returns the allocations made by the
/// ticking thread after the first `warmup` ticks, and the plans the servo accepted.
fn count_tick_allocations(
    name: &str,
    ticks: u64,
    warmup: u64,
    stalled_optimizer: bool,
) -> (u64, u64) {
    let cfg = config(name);
    let mut a = assemble(&cfg).unwrap();
    let stop = a.stop.clone();
    let mut optimizer = None;
    let mut stalled = None;
    if let Some((planner, links, timing)) = a.optimizer.take() {
        if stalled_optimizer {
            // Holds the channel ends but never reads a snapshot: the worst optimizer.
            stalled = Some((planner, links));
        } else {
            let stop = stop.clone();
            optimizer = Some(std::thread::spawn(move || {
                mpc::optimizer_loop(planner, links, timing, stop)
            }));
        }
    }
    let mut events = a.events;
    let drain_stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let ds = drain_stop.clone();
    let drainer = std::thread::spawn(move || {
        let mut accepted = 0u64;
        while !ds.load(Ordering::Relaxed) {
            while let Ok(e) = events.pop() {
                if let Event::Plan { accepted: true, .. } = e {
                    accepted += 1;
                }
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        accepted
    });
    let start = rt::now_ns() + 1_000_000;
    mpc::START_NS.store(start, Ordering::Relaxed);
    let mut core = a.core;
    core.arm(0.0).unwrap();
    let period = cfg.timing.servo_period;
    let mut counted = 0;
    let period_ns = (period * 1e9).round() as i64;
    for i in 0..ticks {
        if i == warmup {
            COUNT.with(|n| n.set(0));
            COUNTING.with(|c| c.set(true));
        }
        // The daemon's own schedule: absolute deadlines, so plans arrive on time.
        rt::sleep_until_ns(start + i as i64 * period_ns);
        let c = core.tick(i, 0);
        assert_eq!(c, evompc::daemon::servo::Control::Continue, "tick {i}");
        counted = count();
    }
    COUNTING.with(|c| c.set(false));
    stop.store(1, Ordering::Relaxed);
    drop(core);
    drop(stalled);
    if let Some(t) = optimizer {
        t.join().unwrap();
    }
    drain_stop.store(true, Ordering::Relaxed);
    let accepted = drainer.join().unwrap();
    (counted, accepted)
}

#[test]
fn servo_ticks_do_not_allocate_with_the_mpc() {
    // 3000 ticks at 1 ms: 37 intervals, plans received, swapped in and played.
    let (n, accepted) = count_tick_allocations("beam.toml", 3000, 200, false);
    assert_eq!(n, 0, "allocations in the servo tick");
    assert!(
        accepted > 10,
        "the plan hand-over was exercised ({accepted} plans)"
    );
}

#[test]
fn servo_ticks_do_not_allocate_with_pd_or_free() {
    // These run the servo at T_s = 40 ms: 50 ticks are 2 s.
    assert_eq!(count_tick_allocations("beam-pd.toml", 50, 5, false).0, 0);
    assert_eq!(count_tick_allocations("beam-free.toml", 50, 5, false).0, 0);
}

#[test]
fn servo_never_waits_on_a_stalled_optimizer() {
    // If any tick blocked on the optimizer this would hang; the watchdog below fails it.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let (n, accepted) = count_tick_allocations("beam.toml", 1000, 100, true);
        let _ = tx.send((n, accepted));
    });
    let (n, accepted) = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("servo ticks completed without waiting for the optimizer");
    assert_eq!(n, 0);
    assert_eq!(accepted, 0, "a stalled optimizer delivers nothing");
}

#[test]
fn the_counter_does_see_allocations() {
    COUNTING.with(|c| c.set(true));
    let before = count();
    let b = std::hint::black_box(Box::new([0u8; 64]));
    let after = count();
    COUNTING.with(|c| c.set(false));
    drop(b);
    assert!(after > before);
}
