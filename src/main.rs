//! The `evompc` binary: everything lives in the library; this only hands over.

/// Blocks the daemon's stop signals at the first instruction of the program's own code
/// (a constructor, before the runtime and `main`), so a SIGTERM sent right after exec
/// waits for the signal thread instead of killing a process that may arm a rig.
extern "C" fn block_stop_signals_at_load() {
    let _ = evompc::daemon::signals::block_stop_signals();
}

#[used]
#[unsafe(link_section = ".init_array")]
static BLOCK_AT_LOAD: extern "C" fn() = block_stop_signals_at_load;

fn main() -> std::process::ExitCode {
    evompc::cli::main()
}
