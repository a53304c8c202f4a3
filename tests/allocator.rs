//! `ops::tune_allocator` keeps freed buffers for reuse: a second buffer of a training step's
//! size must not fault its pages in again (with glibc's defaults it does, page by page).

/// Minor page faults of the calling thread so far.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn minor_faults() -> i64 {
    // SAFETY: getrusage writes one `rusage` struct, which we own.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    assert_eq!(unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut u) }, 0);
    u.ru_minflt
}

/// Faults taken while a step's worth of buffers (`count` of `bytes` each, all alive at once, as
/// a step's activations are) is allocated, filled and freed.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn faults_of_step(count: usize, bytes: usize) -> i64 {
    let before = minor_faults();
    let bufs: Vec<Vec<u8>> = (0..count).map(|_| vec![1u8; bytes]).collect();
    drop(std::hint::black_box(bufs));
    minor_faults() - before
}

#[test]
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn a_steps_freed_buffers_are_reused_without_page_faults() {
    if std::env::var_os("GLIBC_TUNABLES").is_some() {
        eprintln!("GLIBC_TUNABLES is set: the allocator is the user's to tune; nothing to check");
        return;
    }
    // 32 buffers of 1 MiB: 8,192 pages, like a 64x64 step's larger activations and gradients.
    let (count, bytes) = (32, 1 << 20);
    let pages = (count * bytes / 4096) as i64;
    // Untuned: once the first buffers are freed, glibc serves this size from its heap, but
    // returns the heap's free top to the kernel when the step's buffers are freed, so every
    // later step faults its pages in again.
    let untuned: Vec<i64> = (0..3).map(|_| faults_of_step(count, bytes)).collect();
    assert!(
        untuned[1..].iter().all(|&f| f >= pages / 2),
        "expected glibc's default to fault each step's buffers in again: {untuned:?} faults"
    );
    uvonav::ops::tune_allocator();
    let tuned: Vec<i64> = (0..3).map(|_| faults_of_step(count, bytes)).collect();
    eprintln!("faults per step of {pages} pages: untuned {untuned:?}, tuned {tuned:?}");
    // The first tuned step may grow the heap; the later ones reuse it.
    assert!(
        tuned[1..].iter().all(|&f| f < pages / 8),
        "freed buffers should be reused: {tuned:?} faults for {pages} pages a step"
    );
}
