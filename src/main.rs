//! The `uvonav` binary: parses the command line and hands over to `uvonav::cli`.

fn main() {
    if let Err(e) = uvonav::cli::run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
