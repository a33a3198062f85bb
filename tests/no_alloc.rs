//! `run` allocates nothing: a counting global allocator watches each generated model's `run`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use blind::models::{ar_head, encoder, flow_head};

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_during(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.with(|c| c.get());
    f();
    ALLOCATIONS.with(|c| c.get()) - before
}

#[test]
fn generated_models_do_not_allocate() {
    let mut ea = Box::new(encoder::Arena::new());
    let mut ei = Box::new(encoder::Inputs::zeroed());
    ei.speed = [20.0; 12];
    let mut eo = Box::new(encoder::Outputs::zeroed());
    assert_eq!(
        allocations_during(|| encoder::run(&mut ea, &ei, &mut eo)),
        0
    );

    let mut aa = Box::new(ar_head::Arena::new());
    let mut ai = Box::new(ar_head::Inputs::zeroed());
    ai.tokens = eo.tokens;
    let mut ao = Box::new(ar_head::Outputs::zeroed());
    assert_eq!(
        allocations_during(|| ar_head::run(&mut aa, &ai, &mut ao)),
        0
    );

    let mut fa = Box::new(flow_head::Arena::new());
    let mut fi = Box::new(flow_head::Inputs::zeroed());
    fi.tokens = eo.tokens;
    let mut fo = Box::new(flow_head::Outputs::zeroed());
    assert_eq!(
        allocations_during(|| flow_head::run(&mut fa, &fi, &mut fo)),
        0
    );

    // The counter itself works.
    assert!(allocations_during(|| drop(vec![1u8; 16])) >= 1);
}
