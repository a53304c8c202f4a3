//! The `uvonav` binary: parses the command line and hands over to `uvonav::cli`.

fn main() {
    // Printing into a closed pipe (`uvonav ... | head`) ends the process quietly, as for any Unix
    // tool, instead of panicking on the write error.
    #[cfg(unix)]
    // SAFETY: sets this process's SIGPIPE action to the default, before any thread starts.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // Before any thread starts: candle reads this when its thread pool starts.
    uvonav::ops::tune_candle_threads();
    uvonav::ops::tune_allocator();
    // The whole command on a worker of the kernels' thread pool (see `on_pool`).
    if let Err(e) = uvonav::ops::on_pool(uvonav::cli::run) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
