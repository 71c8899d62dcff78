//! Value parsers shared by the subcommands' flags.

use crate::geometry::Intrinsics;

/// Parses `fx,fy,cx,cy`; shared by every command that takes intrinsics on the command line.
pub(crate) fn parse_intrinsics(s: &str) -> Result<Intrinsics, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| {
            x.trim()
                .parse::<f64>()
                .map_err(|_| format!("`{x}` is not a number"))
        })
        .collect::<Result<_, _>>()?;
    let [fx, fy, cx, cy] = v[..] else {
        return Err(format!(
            "expected 4 comma-separated numbers fx,fy,cx,cy, got {}",
            v.len()
        ));
    };
    let k = Intrinsics::new(fx, fy, cx, cy);
    if !k.is_valid() {
        return Err("focal lengths must be positive and all values finite".into());
    }
    Ok(k)
}
