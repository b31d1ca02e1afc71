//! Where tpp's own messages go. Under `-q` the libraries' own printing on stderr (ONNX
//! Runtime's log, anything a native library prints) is silenced by pointing file descriptor 2
//! at /dev/null; tpp keeps a copy of the real stderr, and its error messages go
//! there. Nothing here parses or formats messages.

use std::io::Write;
use std::sync::OnceLock;

/// The real stderr, once fd 2 has been pointed at /dev/null.
static REAL: OnceLock<std::fs::File> = OnceLock::new();

/// Silences everything written to fd 2 from now on, except what goes through [`write_line`].
pub fn silence_libraries() -> std::io::Result<()> {
    let copy = rustix::io::dup(std::io::stderr())?;
    let null = std::fs::OpenOptions::new().write(true).open("/dev/null")?;
    rustix::stdio::dup2_stderr(&null)?;
    let _ = REAL.set(std::fs::File::from(copy));
    Ok(())
}

/// Writes one line to the real stderr (even under `-q`).
pub fn write_line(line: &str) {
    match REAL.get() {
        Some(mut f) => {
            let _ = writeln!(f, "{line}");
        }
        None => eprintln!("{line}"),
    }
}
