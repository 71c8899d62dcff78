//! Side files next to a clip: GPX tracks (`<trkpt lat lon><ele/><time/><speed/></trkpt>`) and
//! NMEA 0183 logs (`$..RMC` for position, speed and validity; `$..GGA` for fix quality, HDOP and
//! altitude). Times become seconds from the first fix, with the fix's absolute UTC time kept in
//! `Telemetry::start_unix_s` (GPX times; NMEA RMC time + date), so `super::load_clip_telemetry`
//! can place them on the clip's time axis. Bad lines and points are reported in `warnings` and
//! skipped; a file with no usable fix, or one that is neither format, is an error.

use super::{GpsSample, Telemetry, TelemetryError, TelemetrySource};

/// Knots → metres per second.
const MPS_PER_KNOT: f64 = 0.514_444;

fn attr(tag: &str, name: &str) -> Option<f64> {
    let at = tag.find(&format!("{name}="))? + name.len() + 1;
    let quote = tag[at..].chars().next()?;
    let rest = &tag[at + 1..];
    rest[..rest.find(quote)?].trim().parse().ok()
}

fn element<'a>(body: &'a str, name: &str) -> Option<&'a str> {
    let open = format!("<{name}>");
    let start = body.find(&open)? + open.len();
    let end = body[start..].find(&format!("</{name}>"))? + start;
    Some(body[start..end].trim())
}

/// Seconds of an RFC 3339 UTC time (`2019-11-18T11:10:05.123Z`), from the unix epoch.
fn rfc3339_seconds(text: &str) -> Option<f64> {
    let (date, time) = text.trim().trim_end_matches('Z').split_once('T')?;
    let mut d = date.split('-').map(|p| p.parse::<i64>().ok());
    let (y, m, day) = (d.next()??, d.next()??, d.next()??);
    let mut t = time.split(':');
    let (h, min) = (
        t.next()?.parse::<f64>().ok()?,
        t.next()?.parse::<f64>().ok()?,
    );
    let s: f64 = t.next()?.parse().ok()?;
    Some(days_from_civil(y, m, day) as f64 * 86_400.0 + h * 3600.0 + min * 60.0 + s)
}

/// Days since 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's algorithm).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// Longest side file accepted, bytes (a 1 Hz GPX log at ~120 bytes a point: ~38 hours).
pub const MAX_SIDE_FILE_BYTES: usize = 16 << 20;

/// Parses an uploaded side file, GPX or NMEA, told apart by its content (never its name): XML
/// with `<gpx` or `<trkpt` is GPX, a line starting with `$` is NMEA.
pub fn parse_side_file(bytes: &[u8]) -> Result<Telemetry, TelemetryError> {
    let text = std::str::from_utf8(bytes).map_err(|e| TelemetryError::Malformed {
        what: format!(
            "not UTF-8 text (byte {}), so neither GPX nor NMEA",
            e.valid_up_to()
        ),
    })?;
    let head = &text[..text.len().min(4096)];
    if head.contains("<gpx") || head.contains("<trkpt") {
        parse_gpx(text)
    } else if text
        .lines()
        .take(50)
        .any(|l| l.trim_start().starts_with('$'))
    {
        parse_nmea(text)
    } else {
        Err(TelemetryError::Malformed {
            what: "neither GPX (no <gpx>/<trkpt>) nor NMEA (no line starting with $)".into(),
        })
    }
}

/// Parses a GPX file's track points.
pub fn parse_gpx(text: &str) -> Result<Telemetry, TelemetryError> {
    let mut out = Telemetry::new(TelemetrySource::Gpx);
    let mut t0 = None;
    for (k, chunk) in text.split("<trkpt").skip(1).enumerate() {
        let Some(tag_end) = chunk.find('>') else {
            continue;
        };
        let tag = &chunk[..tag_end];
        let body = chunk[tag_end..].split("</trkpt>").next().unwrap_or("");
        let (Some(lat), Some(lon)) = (attr(tag, "lat"), attr(tag, "lon")) else {
            out.warnings
                .push(format!("gpx trkpt {k}: no lat/lon; skipped"));
            continue;
        };
        let Some(t) = element(body, "time").and_then(rfc3339_seconds) else {
            out.warnings
                .push(format!("gpx trkpt {k}: no or bad <time>; skipped"));
            continue;
        };
        let t0 = *t0.get_or_insert(t);
        out.start_unix_s.get_or_insert(t0);
        out.gps.push(GpsSample {
            t: t - t0,
            lat,
            lon,
            alt: element(body, "ele")
                .and_then(|e| e.parse().ok())
                .unwrap_or(f64::NAN),
            speed: element(body, "speed")
                .and_then(|e| e.parse().ok())
                .unwrap_or(f64::NAN),
            fix: element(body, "fix").map(|f| match f {
                "2d" => 2,
                "3d" | "dgps" => 3,
                _ => 0,
            }),
            dop: element(body, "hdop").and_then(|e| e.parse().ok()),
        });
    }
    out.fill_missing_speeds();
    if out.gps.is_empty() {
        return Err(TelemetryError::Malformed {
            what: "gpx: no track point with lat, lon and time".into(),
        });
    }
    Ok(out)
}

/// `ddmm.mmmm` + hemisphere → signed degrees.
fn nmea_degrees(value: &str, hemisphere: &str) -> Option<f64> {
    let v: f64 = value.parse().ok()?;
    let degrees = (v / 100.0).trunc() + (v % 100.0) / 60.0;
    match hemisphere {
        "N" | "E" => Some(degrees),
        "S" | "W" => Some(-degrees),
        _ => None,
    }
}

fn nmea_time(hhmmss: &str) -> Option<f64> {
    if hhmmss.len() < 6 {
        return None;
    }
    let h: f64 = hhmmss[0..2].parse().ok()?;
    let m: f64 = hhmmss[2..4].parse().ok()?;
    let s: f64 = hhmmss[4..].parse().ok()?;
    Some(h * 3600.0 + m * 60.0 + s)
}

/// The sentence between `$` and `*` if its checksum (XOR of those bytes) is right.
fn checked(line: &str) -> Result<&str, String> {
    let line = line.trim();
    let body = line.strip_prefix('$').ok_or("does not start with $")?;
    let (data, sum) = body.split_once('*').ok_or("no *checksum")?;
    let want = u8::from_str_radix(sum.trim(), 16).map_err(|_| "bad checksum digits")?;
    let got = data.bytes().fold(0u8, |a, b| a ^ b);
    if got != want {
        return Err(format!("checksum {got:02X}, line says {want:02X}"));
    }
    Ok(data)
}

/// Parses an NMEA log: one fix per RMC sentence, with GGA's quality, HDOP and altitude of the
/// same second when present.
pub fn parse_nmea(text: &str) -> Result<Telemetry, TelemetryError> {
    let mut out = Telemetry::new(TelemetrySource::Nmea);
    // GGA of a time of day: (quality, hdop, altitude).
    let mut gga: Vec<(f64, u8, Option<f64>, f64)> = Vec::new();
    let mut rmc: Vec<(f64, f64, f64, f64, Option<u32>)> = Vec::new();
    for (n, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let data = match checked(line) {
            Ok(d) => d,
            Err(why) => {
                out.warnings
                    .push(format!("nmea line {}: {why}; skipped", n + 1));
                continue;
            }
        };
        let f: Vec<&str> = data.split(',').collect();
        let kind = f[0].get(2..).unwrap_or("");
        match kind {
            "RMC" if f.len() >= 10 => {
                if f[2] != "A" {
                    continue; // void fix
                }
                let (Some(t), Some(lat), Some(lon)) = (
                    nmea_time(f[1]),
                    nmea_degrees(f[3], f[4]),
                    nmea_degrees(f[5], f[6]),
                ) else {
                    out.warnings
                        .push(format!("nmea line {}: bad RMC fields; skipped", n + 1));
                    continue;
                };
                let speed = f[7]
                    .parse::<f64>()
                    .map(|k| k * MPS_PER_KNOT)
                    .unwrap_or(f64::NAN);
                rmc.push((t, lat, lon, speed, f[9].parse().ok()));
            }
            "GGA" if f.len() >= 10 => {
                if let Some(t) = nmea_time(f[1]) {
                    let quality = f[6].parse().unwrap_or(0);
                    gga.push((
                        t,
                        quality,
                        f[8].parse().ok(),
                        f[9].parse().unwrap_or(f64::NAN),
                    ));
                }
            }
            _ => {}
        }
    }
    let Some(&(t0, ..)) = rmc.first() else {
        return Err(TelemetryError::Malformed {
            what: "nmea: no valid RMC sentence".into(),
        });
    };
    // RMC date `ddmmyy` (two-digit years are 2000–2099: NMEA 0183 logs postdate 2000).
    out.start_unix_s = rmc.first().and_then(|r| r.4).map(|ddmmyy| {
        let (d, m, y) = (ddmmyy / 10_000, ddmmyy / 100 % 100, ddmmyy % 100);
        days_from_civil(2000 + i64::from(y), i64::from(m), i64::from(d)) as f64 * 86_400.0 + t0
    });
    let mut day = 0.0;
    let mut last = t0;
    for (t, lat, lon, speed, _date) in rmc {
        if t < last {
            day += 86_400.0; // midnight passed
        }
        last = t;
        let g = gga.iter().find(|g| (g.0 - t).abs() < 0.5);
        out.gps.push(GpsSample {
            t: t + day - t0,
            lat,
            lon,
            alt: g.map_or(f64::NAN, |g| g.3),
            speed,
            // GGA quality 1 = GPS fix, 2 = DGPS: a 3D fix in GPMF terms; 0 = none.
            fix: g.map(|g| if g.1 > 0 { 3 } else { 0 }),
            dop: g.and_then(|g| g.2),
        });
    }
    out.fill_missing_speeds();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_seconds_counts_from_the_epoch() {
        assert_eq!(rfc3339_seconds("1970-01-02T00:00:01Z"), Some(86_401.0));
        assert_eq!(rfc3339_seconds("2000-03-01T00:00:00Z"), Some(951_868_800.0));
    }

    #[test]
    fn side_files_are_told_apart_by_content_and_keep_their_absolute_start() {
        let gpx = r#"<gpx><trk><trkseg><trkpt lat="1" lon="2"><time>1970-01-02T00:00:01Z</time></trkpt></trkseg></trk></gpx>"#;
        let t = parse_side_file(gpx.as_bytes()).unwrap();
        assert_eq!(
            (t.source, t.start_unix_s),
            (TelemetrySource::Gpx, Some(86_401.0))
        );
        // 12:00:00 on 13 Dec 2026 (RMC date 131226).
        let nmea = "$GPRMC,120000.00,A,4807.038,N,01131.000,E,010.0,084.4,131226,,,A*53\n";
        let t = parse_side_file(nmea.as_bytes()).unwrap();
        let expected = days_from_civil(2026, 12, 13) as f64 * 86_400.0 + 43_200.0;
        assert_eq!(
            (t.source, t.start_unix_s),
            (TelemetrySource::Nmea, Some(expected))
        );
        assert!(parse_side_file(b"lat,lon\n1,2\n").is_err());
        assert!(parse_side_file(&[0xff, 0xfe, 0x00]).is_err());
    }
}
