//! Work split over scoped threads in contiguous blocks, results in index order: what a block
//! computes cannot depend on how many blocks there are, so neither can the result.

use std::ops::Range;

/// Every available core (1 when that cannot be told): the default thread count.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The threads a `--threads N` option asks for: `N`, or every core without it.
pub fn threads(n: Option<u64>) -> usize {
    n.map_or_else(cores, |n| usize::try_from(n).unwrap_or(usize::MAX))
}

/// `work` over `0..n` split into up to `threads` contiguous blocks, one scoped thread each
/// (no thread for a single block), the blocks' outputs concatenated in index order. A panic in
/// a block is resumed in the caller.
pub(crate) fn par_blocks<T: Send>(
    n: usize,
    threads: usize,
    work: impl Fn(Range<usize>) -> Vec<T> + Sync,
) -> Vec<T> {
    let threads = threads.clamp(1, n.max(1));
    if threads == 1 {
        return work(0..n);
    }
    let block = n.div_ceil(threads);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (work, range) = (&work, (t * block).min(n)..((t + 1) * block).min(n));
                scope.spawn(move || work(range))
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    })
}
