//! The `lesv` binary: every verb of the service (serve, fuse, query clients, demo, store
//! maintenance). Thin: parses arguments, calls the library, prints results.

mod cli;

/// Large buffers on huge pages (see `LargePages`).
#[global_allocator]
static ALLOCATOR: lesv_fusion::LargePages = lesv_fusion::LargePages;

fn main() -> std::process::ExitCode {
    lesv_fusion::tune_allocator();
    cli::main()
}
