//! RFC 3339 timestamps at the API edge (`2026-12-13T10:00:00.123Z`), to and from the store's
//! unix milliseconds. Written out (civil-from-days, Howard Hinnant's algorithm) to avoid a date
//! crate for two conversions.

use crate::domain::UnixMillis;

const MS_PER_DAY: i64 = 86_400_000;

fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

fn civil_from_days(z: i64) -> (i64, i64, i64) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    (yoe + era * 400 + if m <= 2 { 1 } else { 0 }, m, d)
}

/// `YYYY-MM-DDTHH:MM:SS.mmmZ`, UTC.
pub fn rfc3339_from_millis(t: UnixMillis) -> String {
    let (days, ms) = (t.0.div_euclid(MS_PER_DAY), t.0.rem_euclid(MS_PER_DAY));
    let (y, m, d) = civil_from_days(days);
    let s = ms / 1000;
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
        s / 3600,
        s / 60 % 60,
        s % 60,
        ms % 1000
    )
}

/// Parses `YYYY-MM-DDTHH:MM:SS[.fraction](Z|±HH:MM)`; the error says what form is expected.
pub fn millis_from_rfc3339(s: &str) -> Result<UnixMillis, String> {
    let bad = || format!("`{s}` is not an RFC 3339 time like 2026-12-13T10:00:00Z");
    let b = s.as_bytes();
    if b.len() < 20 || b[4] != b'-' || b[7] != b'-' || !matches!(b[10], b'T' | b't' | b' ') {
        return Err(bad());
    }
    if b[13] != b':' || b[16] != b':' {
        return Err(bad());
    }
    let num = |r: std::ops::Range<usize>| -> Result<i64, String> {
        let part = s.get(r).ok_or_else(bad)?;
        if !part.bytes().all(|c| c.is_ascii_digit()) {
            return Err(bad());
        }
        part.parse().map_err(|_| bad())
    };
    let (y, mo, d, h, mi, sec) = (
        num(0..4)?,
        num(5..7)?,
        num(8..10)?,
        num(11..13)?,
        num(14..16)?,
        num(17..19)?,
    );
    if !(1..=12).contains(&mo) || !(1..=31).contains(&d) || h > 23 || mi > 59 || sec > 60 {
        return Err(bad());
    }
    let mut rest = &s[19..];
    let mut frac_ms = 0i64;
    if let Some(after) = rest.strip_prefix('.') {
        let digits = after.bytes().take_while(u8::is_ascii_digit).count();
        if digits == 0 {
            return Err(bad());
        }
        let padded = format!("{:0<3}", &after[..digits.min(3)]);
        frac_ms = padded.parse().map_err(|_| bad())?;
        rest = &after[digits..];
    }
    let offset_min = match rest {
        "Z" | "z" => 0,
        _ if rest.len() == 6 && matches!(&rest[..1], "+" | "-") && &rest[3..4] == ":" => {
            let sign = if rest.starts_with('-') { -1 } else { 1 };
            let (oh, om): (i64, i64) = (
                rest[1..3].parse().map_err(|_| bad())?,
                rest[4..6].parse().map_err(|_| bad())?,
            );
            sign * (oh * 60 + om)
        }
        _ => return Err(bad()),
    };
    let days = days_from_civil(y, mo, d);
    let ms = days * MS_PER_DAY + ((h * 60 + mi - offset_min) * 60 + sec) * 1000 + frac_ms;
    Ok(UnixMillis(ms))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_offsets() {
        let t = millis_from_rfc3339("2026-12-13T10:00:00.123Z").unwrap();
        assert_eq!(rfc3339_from_millis(t), "2026-12-13T10:00:00.123Z");
        assert_eq!(
            millis_from_rfc3339("1970-01-01T00:00:00Z").unwrap(),
            UnixMillis(0)
        );
        assert_eq!(
            millis_from_rfc3339("2026-12-13T12:00:00+02:00").unwrap(),
            millis_from_rfc3339("2026-12-13T10:00:00Z").unwrap()
        );
        assert_eq!(
            rfc3339_from_millis(UnixMillis(951_782_400_000)),
            "2000-02-29T00:00:00.000Z"
        );
        assert!(millis_from_rfc3339("yesterday").is_err());
        assert!(millis_from_rfc3339("2026-13-01T00:00:00Z").is_err());
    }
}
