//! The model crate's invariant, counted: after `Rk4::new` / `Rk4Vjp::new` neither a step,
//! a backward step, an advance nor a model's derivative or vector–Jacobian product
//! allocates (or frees), for every built-in model. A binary of its own: it installs a
//! counting global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use evompc_model::{
    ArmParams, BeamParams, BeamPendulum, BeamReduced, Model, Rk4, Rk4Vjp, TwoLinkArm,
};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

fn note() {
    // try_with: the allocator runs while thread-locals are torn down too.
    let _ = COUNTING.try_with(|c| {
        if c.get() {
            let _ = COUNT.try_with(|n| n.set(n.get() + 1));
        }
    });
}

// SAFETY: every call is forwarded to the system allocator unchanged; only counted.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note();
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations (and frees) while `f` runs on this thread.
fn counted(f: impl FnOnce()) -> u64 {
    COUNT.with(|n| n.set(0));
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    COUNT.with(|n| n.get())
}

/// Steps, advances and backward steps of `model` from `x` under `u`, counted.
fn integrate_counted(model: &dyn Model, x: &[f64], u: &[f64]) -> u64 {
    let n = model.state_dim();
    let mut rk4 = Rk4::new(n);
    let mut vjp = Rk4Vjp::new(n);
    let (mut state, mut dx) = (x.to_vec(), vec![0.0; n]);
    let (mut lx, mut lu, mut gx) = (vec![1.0; n], vec![0.0; u.len()], vec![0.0; n]);
    counted(|| {
        for _ in 0..200 {
            rk4.step(model, &mut state, u, 0.001);
            model.derivative(&state, u, &mut dx);
            model.derivative_vjp(&state, u, &dx, &mut gx, &mut lu);
            vjp.step_back(model, &state, u, 0.001, &mut lx, &mut lu);
        }
        rk4.advance(model, &mut state, u, 0.04, 0.001);
    })
}

#[test]
fn no_built_in_model_allocates_in_a_step_after_its_scratch_is_made() {
    let beam = BeamPendulum::new(BeamParams::default());
    let reduced = BeamReduced::new(BeamParams::default());
    let arm = TwoLinkArm::new(ArmParams::default());
    let cases: [(&dyn Model, &[f64], &[f64]); 3] = [
        (&beam, &[0.1, 0.2, 0.0, 0.0], &[0.3]),
        (&reduced, &[0.1, 0.2, 0.0, 0.0], &[1.0]),
        (&arm, &[0.3, 0.5, 0.0, 0.0], &[1.0, -1.0]),
    ];
    for (model, x, u) in cases {
        assert_eq!(
            integrate_counted(model, x, u),
            0,
            "{}: allocations after Rk4::new",
            model.name()
        );
    }
}

#[test]
fn the_counter_counts() {
    // A test of a zero that could not be anything else would hold nothing.
    assert!(counted(|| drop(std::hint::black_box(vec![0u8; 64]))) >= 1);
}
