//! A CILQR solve allocates nothing once its controller exists.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Only the test's own thread is counted: the test harness's main thread allocates while the
    // test runs (its bookkeeping of the running test), and on a loaded machine that overlapped
    // the measured loop (CI once counted 4). A const-initialised Cell<bool> needs no allocation.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static A: Counting = Counting;

#[test]
fn cilqr_controllers_do_not_allocate_per_tick() {
    use vpd_control::{controller_by_name, ControlInput, ControlParams, LeadObservation};
    let params = ControlParams::default();
    let (mut lat, mut lon) = controller_by_name("vpc-cilqr", &params).unwrap();
    let (mut u, mut s) = (Vec::with_capacity(64), Vec::with_capacity(256));
    let mut input = ControlInput {
        offset_m: 0.8,
        heading_rad: 0.03,
        curvature_10: 0.02,
        speed_mps: 22.0,
        target_speed_mps: 22.0,
        dt_s: 0.05,
        ..ControlInput::default()
    };
    input.lead = Some(LeadObservation {
        gap_m: 30.0,
        speed_mps: 18.0,
        accel_mps2: 0.0,
    });
    lat.step(&input);
    lon.step(&input);
    let before = ALLOCS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(true));
    for i in 0..200 {
        input.offset_m = 0.8 * (1.0 - i as f64 / 200.0);
        input.speed_mps = 22.0 - i as f64 * 0.01;
        if i == 100 {
            lat.reset(); // a cold solve too
        }
        lat.step(&input);
        lon.step(&input);
        lat.plan(&mut u, &mut s);
        lon.plan(&mut u, &mut s);
    }
    COUNTING.with(|c| c.set(false));
    assert_eq!(ALLOCS.load(Ordering::Relaxed) - before, 0);
}
