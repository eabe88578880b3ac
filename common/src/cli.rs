//! Command-line helpers shared by `stereonav`, `stereonav-agent` and `stereonav-tools`.

/// `println!` that returns an error instead of panicking when stdout is closed (`| head`).
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)?
    }};
}

/// An error and its sources, each once, joined by ": " (what a client or a user is told).
/// A source whose message the error already ends with is not repeated.
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let part = s.to_string();
        if !text.ends_with(&part) {
            text.push_str(": ");
            text.push_str(&part);
        }
        source = s.source();
    }
    text
}

/// A binary's `main`: installs the logging, runs `run` and ends on its error as
/// [`exit_on_error`] does.
pub fn run_binary<E: AsRef<dyn std::error::Error + 'static>>(run: impl FnOnce() -> Result<(), E>) {
    crate::logging::init();
    if let Err(e) = run() {
        exit_on_error(e.as_ref());
    }
}

/// Ends a binary on an error: "error: …" with each cause once on stderr and exit status 2,
/// or quietly when stdout's reader went away (`stereonav bench … | head`).
pub fn exit_on_error(e: &(dyn std::error::Error + 'static)) -> ! {
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cause {
        if c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
        {
            std::process::exit(0);
        }
        cause = c.source();
    }
    eprintln!("error: {}", error_chain(e));
    std::process::exit(2);
}

/// Parses a point `X,Y` in metres (a goal, a start), both finite.
pub fn parse_xy(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').collect();
    let [x, y] = parts.as_slice() else {
        return Err(format!("expected X,Y in metres, got {s:?}"));
    };
    let x: f64 = x
        .trim()
        .parse()
        .map_err(|_| format!("X {x:?} is not a number"))?;
    let y: f64 = y
        .trim()
        .parse()
        .map_err(|_| format!("Y {y:?} is not a number"))?;
    if !(x.is_finite() && y.is_finite()) {
        return Err(format!("point {s:?} must be finite"));
    }
    Ok([x, y])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("cannot read camera.json")]
    struct Outer(#[source] std::io::Error);

    #[test]
    fn each_cause_once() {
        let e = Outer(std::io::Error::other("permission denied"));
        assert_eq!(
            error_chain(&e),
            "cannot read camera.json: permission denied"
        );
    }

    #[test]
    fn points() {
        assert_eq!(parse_xy(" 1.5, -2 "), Ok([1.5, -2.0]));
        assert!(parse_xy("1;2").is_err_and(|e| e.contains("X,Y")));
        assert!(parse_xy("1,2,3").is_err());
        assert!(parse_xy("a,2").is_err_and(|e| e.contains("not a number")));
        assert!(parse_xy("inf,2").is_err_and(|e| e.contains("finite")));
    }
}
