//! Inference allocates nothing: a counting global allocator watches each generated model's `run`,
//! the flow sampler and every predictor's `predict`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use blind::baselines::{Ctrv, KCtrv};
use blind::models::{ar_head, encoder, flow_head};
use blind::predictor::{ArPredictor, FlowPredictor, Precision};
use blind::types::{Distribution, History, IntentModel};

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

    let mut x = [0.0f32; 200];
    let bases = x;
    assert_eq!(
        allocations_during(|| flow_head::sample(&mut fa, &eo.tokens, &bases, &mut x)),
        0
    );

    // The counter itself works.
    assert!(allocations_during(|| drop(vec![1u8; 16])) >= 1);
}

#[test]
fn predict_does_not_allocate() {
    let h = History {
        speed: [12.0; 12],
        curvature: [0.01; 12],
        ..Default::default()
    };
    let mut d = Box::new(Distribution::default());
    let mut models: Vec<Box<dyn IntentModel>> = vec![
        Box::new(ArPredictor::new()),
        Box::new(FlowPredictor::new(42)),
        Precision::Int8.ar(),
        Precision::Int8.flow(42),
        Box::new(Ctrv),
        Box::new(KCtrv),
    ];
    for m in models.iter_mut() {
        m.predict(&h, 10, &mut d); // warm-up
        let n = allocations_during(|| {
            m.predict(&h, 10, &mut d);
            m.predict(&h, 3, &mut d);
        });
        assert_eq!(n, 0, "{}", m.name());
    }
    assert!(allocations_during(|| drop(vec![1u8; 16])) >= 1);
}
