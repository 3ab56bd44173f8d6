//! The `evompc` binary: everything lives in the library; this only hands over.

/// At the first instruction of the program's own code (a constructor, before the runtime
/// and `main`): the daemon's stop signals are blocked, so a SIGTERM sent right after exec
/// waits for the signal thread instead of killing a process that may arm a rig, and a
/// closed stdout is noted before the runtime hides it.
extern "C" fn at_load() {
    evompc::cli::at_load();
}

#[used]
#[unsafe(link_section = ".init_array")]
static AT_LOAD: extern "C" fn() = at_load;

fn main() -> std::process::ExitCode {
    evompc::cli::main()
}
