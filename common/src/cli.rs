//! Command-line helpers shared by `stereonav`, `stereonav-agent` and `stereonav-tools`.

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

    #[test]
    fn points() {
        assert_eq!(parse_xy(" 1.5, -2 "), Ok([1.5, -2.0]));
        assert!(parse_xy("1;2").is_err_and(|e| e.contains("X,Y")));
        assert!(parse_xy("1,2,3").is_err());
        assert!(parse_xy("a,2").is_err_and(|e| e.contains("not a number")));
        assert!(parse_xy("inf,2").is_err_and(|e| e.contains("finite")));
    }
}
