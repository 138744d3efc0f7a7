//! TORCS track XML (the `params` format of TORCS's tgf library): the segments of the
//! "Main Track" / "Track Segments" section become a curvature profile.
//!
//! Each segment is a `<section>` with `<attstr name="type" val="str|lft|rgt"/>` and `<attnum>`s
//! `lg` (straight length), `radius`, `end radius` and `arc` (unit `deg` or `rad`; lengths `m`,
//! `ft`, `km`, `cm`, `mm`, `in`). A turn whose end radius differs from its radius is built as
//! TORCS's track loader builds it, so that lengths and closure match TORCS: `profil steps`
//! (or, when that is 1, length / `profil steps length` + 1, the segment's or the main track's)
//! sub-arcs of equal length whose radii step linearly from radius to end radius, the length
//! scaled so that the arcs add up to `arc`; with a single step TORCS keeps one arc of the start
//! radius and length arc * (radius + end radius) / 2, and so does vpd. The DOCTYPE's external
//! entities (`&default-surfaces;` ...) are not fetched: they only hold surfaces and objects.

use crate::track::Segment;
use crate::{Error, Result};
use std::path::Path;

pub fn parse_file(path: &Path) -> Result<Vec<Segment>> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    parse_bytes(&bytes, path)
}

/// Parses TORCS XML held in memory; `path` names it in errors.
pub fn parse_bytes(bytes: &[u8], path: &Path) -> Result<Vec<Segment>> {
    let text = match std::str::from_utf8(bytes) {
        Ok(s) => s.to_string(),
        // Older TORCS files are ISO-8859-1.
        Err(_) => bytes.iter().map(|&b| b as char).collect(),
    };
    let text = sanitize(&text);
    let err = |line: u32, msg: String| Error::Torcs {
        path: path.to_path_buf(),
        line,
        msg,
    };
    let doc = roxmltree::Document::parse(&text)
        .map_err(|e| err(e.pos().row, format!("not well-formed XML: {e}")))?;
    let line_of = |n: roxmltree::Node| doc.text_pos_at(n.range().start).row;
    let is_section = |n: &roxmltree::Node, name: &str| {
        n.is_element()
            && n.has_tag_name("section")
            && n.attribute("name").is_some_and(|a| a.eq_ignore_ascii_case(name))
    };
    let main = doc
        .descendants()
        .find(|n| is_section(n, "Main Track"))
        .ok_or_else(|| err(1, "expected a <section name=\"Main Track\">".into()))?;
    let segs = main
        .children()
        .find(|n| is_section(n, "Track Segments") || is_section(n, "segments"))
        .ok_or_else(|| {
            err(
                line_of(main),
                "expected a <section name=\"Track Segments\"> in \"Main Track\"".into(),
            )
        })?;
    // The main track's default step length (0: none).
    let global_step = main
        .children()
        .find(|n| {
            n.is_element() && n.has_tag_name("attnum") && n.attribute("name") == Some("profil steps length")
        })
        .and_then(|n| n.attribute("val"))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .unwrap_or(0.0);
    let mut out = Vec::new();
    for seg in segs
        .children()
        .filter(|n| n.is_element() && n.has_tag_name("section"))
    {
        let line = line_of(seg);
        let sname = seg.attribute("name").unwrap_or("?").to_string();
        let e = |msg: String| err(line, format!("segment \"{sname}\": {msg}"));
        let attr = |tag: &str, name: &str| {
            seg.children()
                .find(|n| n.is_element() && n.has_tag_name(tag) && n.attribute("name") == Some(name))
        };
        let num = |name: &str, kind: Unit| -> Result<Option<f64>> {
            let Some(n) = attr("attnum", name) else {
                return Ok(None);
            };
            let val = n
                .attribute("val")
                .ok_or_else(|| e(format!("attnum \"{name}\" has no val")))?;
            let v: f64 = val
                .trim()
                .parse()
                .map_err(|_| e(format!("attnum \"{name}\": expected a number, got \"{val}\"")))?;
            let unit = n.attribute("unit").unwrap_or("");
            let f = convert(unit, kind)
                .ok_or_else(|| e(format!("attnum \"{name}\": unknown unit \"{unit}\"")))?;
            if !(v * f).is_finite() {
                return Err(e(format!("attnum \"{name}\": not finite")));
            }
            Ok(Some(v * f))
        };
        let ty = attr("attstr", "type")
            .and_then(|n| n.attribute("val"))
            .ok_or_else(|| e("expected <attstr name=\"type\" val=\"str|lft|rgt\"/>".into()))?;
        match ty {
            "str" => {
                let lg = num("lg", Unit::Length)?.ok_or_else(|| e("straight without \"lg\"".into()))?;
                if lg <= 0.0 {
                    return Err(e(format!("expected lg > 0, got {lg}")));
                }
                out.push(Segment::straight(lg));
            }
            "lft" | "rgt" => {
                let sign = if ty == "lft" { 1.0 } else { -1.0 };
                let r0 = num("radius", Unit::Length)?.ok_or_else(|| e("turn without \"radius\"".into()))?;
                let r1 = num("end radius", Unit::Length)?.unwrap_or(r0);
                let arc = num("arc", Unit::Angle)?.ok_or_else(|| e("turn without \"arc\"".into()))?;
                if r0 <= 0.0 || r1 <= 0.0 || arc <= 0.0 {
                    return Err(e(format!(
                        "expected radius, end radius and arc > 0, got {r0}, {r1}, {arc}"
                    )));
                }
                if (r1 - r0).abs() < 1e-9 {
                    out.push(Segment::arc(r0 * arc, sign / r0));
                } else {
                    let length = 0.5 * (r0 + r1) * arc;
                    let profil = attr("attstr", "profil")
                        .and_then(|n| n.attribute("val"))
                        .unwrap_or("spline");
                    let mut steps = if profil == "spline" {
                        num("profil steps", Unit::Count)?.map(|v| v as i64).unwrap_or(1)
                    } else {
                        1
                    };
                    if steps == 1 && profil == "spline" {
                        let lg = num("profil steps length", Unit::Length)?.unwrap_or(global_step);
                        if lg > 0.0 {
                            steps = (length / lg) as i64 + 1;
                        }
                    }
                    if !(1..=100_000).contains(&steps) {
                        return Err(e(format!("expected 1 to 100000 profil steps, got {steps}")));
                    }
                    out.extend(turn(sign, r0, r1, arc, steps as usize));
                }
            }
            other => return Err(e(format!("expected type str, lft or rgt, got \"{other}\""))),
        }
    }
    if out.is_empty() {
        return Err(err(line_of(segs), "\"Track Segments\" holds no segment".into()));
    }
    Ok(out)
}

/// A turn as TORCS builds it: `steps` sub-arcs of equal length with radii stepping linearly from
/// `r0` to `r1`, scaled to turn by `arc` (one step: one arc of radius r0 and the mean length).
fn turn(sign: f64, r0: f64, r1: f64, arc: f64, steps: usize) -> Vec<Segment> {
    if (r1 - r0).abs() < 1e-9 {
        return vec![Segment::arc(r0 * arc, sign / r0)];
    }
    let length = 0.5 * (r0 + r1) * arc;
    if steps <= 1 {
        return vec![Segment::arc(length, sign / r0)];
    }
    let dr = (r1 - r0) / (steps - 1) as f64;
    let mut step_len = length / steps as f64;
    let turned: f64 = (0..steps).map(|i| step_len / (r0 + i as f64 * dr)).sum();
    step_len *= arc / turned;
    (0..steps)
        .map(|i| Segment::arc(step_len, sign / (r0 + i as f64 * dr)))
        .collect()
}

/// A built-in table of (type, lg or arc in degrees, radius, end radius, steps) as segments.
pub(crate) fn segments_of(table: &[(&str, f64, f64, f64, usize)]) -> Vec<Segment> {
    let mut out = Vec::new();
    for &(ty, a, r0, r1, steps) in table {
        match ty {
            "str" => out.push(Segment::straight(a)),
            t => out.extend(turn(
                if t == "lft" { 1.0 } else { -1.0 },
                r0,
                r1,
                a.to_radians(),
                steps,
            )),
        }
    }
    out
}

#[derive(Clone, Copy)]
enum Unit {
    Length,
    Angle,
    Count,
}

fn convert(unit: &str, kind: Unit) -> Option<f64> {
    let u = unit.trim().to_ascii_lowercase();
    match kind {
        Unit::Length => match u.as_str() {
            "" | "m" => Some(1.0),
            "ft" | "feet" => Some(0.3048),
            "km" => Some(1000.0),
            "cm" => Some(0.01),
            "mm" => Some(0.001),
            "in" | "inch" => Some(0.0254),
            _ => None,
        },
        Unit::Count => match u.as_str() {
            "" => Some(1.0),
            _ => None,
        },
        // TORCS's default angle unit is the radian.
        Unit::Angle => match u.as_str() {
            "" | "rad" => Some(1.0),
            "deg" => Some(std::f64::consts::PI / 180.0),
            _ => None,
        },
    }
}

/// Blanks the XML declaration, the DOCTYPE (with its internal subset) and references to
/// entities other than the predefined ones, keeping every newline so that line numbers stay true.
fn sanitize(text: &str) -> String {
    let mut out: Vec<u8> = text.as_bytes().to_vec();
    let blank = |out: &mut Vec<u8>, a: usize, b: usize| {
        for c in &mut out[a..b] {
            if *c != b'\n' {
                *c = b' ';
            }
        }
    };
    if let Some(a) = text.find("<?xml") {
        if let Some(b) = text[a..].find("?>") {
            blank(&mut out, a, a + b + 2);
        }
    }
    if let Some(a) = text.find("<!DOCTYPE") {
        let rest = &text[a..];
        let end = match (rest.find('['), rest.find('>')) {
            (Some(br), Some(gt)) if br < gt => rest.find("]>").map(|e| e + 2),
            (_, Some(gt)) => Some(gt + 1),
            _ => None,
        };
        if let Some(e) = end {
            blank(&mut out, a, a + e);
        }
    }
    // Entity references: &name; with a name that is not predefined or numeric.
    let bytes = text.as_bytes();
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'&' {
            let mut j = i + 1;
            while j < bytes.len()
                && j - i < 64
                && (bytes[j].is_ascii_alphanumeric() || b"_-.:#".contains(&bytes[j]))
            {
                j += 1;
            }
            if j < bytes.len() && bytes[j] == b';' {
                let name = &text[i + 1..j];
                let predefined =
                    matches!(name, "amp" | "lt" | "gt" | "quot" | "apos") || name.starts_with('#');
                if !predefined && out[i] == b'&' {
                    blank(&mut out, i, j + 1);
                }
                i = j;
            }
        }
        i += 1;
    }
    String::from_utf8(out).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Track;

    const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mini-track.xml");

    #[test]
    fn fixture_geometry() {
        let t = Track::parse(&format!("torcs:{FIXTURE}")).unwrap();
        // Per half: 2 x 100 m straight, S-bend of 2 x 30 deg at 25 m, 180 deg as two 90 deg
        // turns of 8 steps with radii 50 -> 70 and 70 -> 50 m (TORCS's stepping).
        let s = t.summary();
        let pi = std::f64::consts::PI;
        let radii: Vec<f64> = (0..8).map(|i| 50.0 + i as f64 * 20.0 / 7.0).collect();
        let base = 60.0 * pi / 2.0 / 8.0;
        let turned: f64 = radii.iter().map(|r| base / r).sum();
        let steps_len = 8.0 * base * (pi / 2.0) / turned;
        let half = 200.0 + 2.0 * 25.0 * pi / 6.0 + 2.0 * steps_len;
        assert!((s.length_m - 2.0 * half).abs() < 1e-3, "{s:?} vs {}", 2.0 * half);
        assert!((s.max_curvature - 1.0 / 25.0).abs() < 1e-9, "{s:?}");
        assert_eq!(s.segments, 8 + 4 * 8);
        assert!(s.closure_error_m < 1.0, "{s:?}");
        assert!((s.winding - 1.0).abs() < 1e-9);
    }

    #[test]
    fn errors_name_file_and_line() {
        let bad = br#"<params><section name="Main Track"><section name="Track Segments">
<section name="a"><attstr name="type" val="str"/><attnum name="lg" val="ten"/></section>
</section></section></params>"#;
        let e = parse_bytes(bad, Path::new("bad.xml")).unwrap_err().to_string();
        assert!(
            e.starts_with("bad.xml:2:") && e.contains("expected a number"),
            "{e}"
        );
        let bad = br#"<params><section name="Main Track"><section name="Track Segments">
<section name="a"><attstr name="type" val="zig"/></section></section></section></params>"#;
        let e = parse_bytes(bad, Path::new("x.xml")).unwrap_err().to_string();
        assert!(e.contains("x.xml:2") && e.contains("str, lft or rgt"), "{e}");
        let e = parse_bytes(b"<params><unclosed></params>", Path::new("y.xml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("y.xml:1") && e.contains("XML"), "{e}");
        let e = parse_bytes(b"<params/>", Path::new("z.xml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("Main Track"), "{e}");
    }

    /// Every installed TORCS road track parses; g-track-3 is the paper's Track A.
    /// Skips when torcs-data is not installed.
    #[test]
    fn installed_torcs_tracks() {
        let dir = Path::new("/usr/share/games/torcs/tracks/road");
        let Ok(entries) = std::fs::read_dir(dir) else {
            eprintln!(
                "skipped: {} not found (apt-get install torcs-data)",
                dir.display()
            );
            return;
        };
        let mut n = 0;
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let xml = e.path().join(format!("{name}.xml"));
            if !xml.exists() {
                continue;
            }
            let t = Track::parse(&format!("torcs:{}", xml.display())).unwrap();
            assert!(t.length() > 500.0, "{name}");
            n += 1;
            if name == "g-track-3" {
                assert!((t.length() - 2843.0).abs() < 1.0, "{}", t.length());
                assert!((t.max_curvature() - 1.0 / 30.0).abs() < 1e-9);
                assert!(t.summary().closure_error_m < 1.0);
                let a = Track::builtin("track-a").unwrap();
                assert!((a.length() - t.length()).abs() < 1e-6);
            }
            if name == "brondehach" {
                let b = Track::builtin("track-b").unwrap();
                assert!((b.length() - t.length()).abs() < 1e-6);
                assert_eq!(b.segments().len(), t.segments().len());
                let same = b.segments().iter().zip(t.segments()).all(|(x, y)| {
                    (x.length - y.length).abs() < 1e-9
                        && (x.k0 - y.k0).abs() < 1e-12
                        && (x.k1 - y.k1).abs() < 1e-12
                });
                assert!(same, "track-b's table is Brondehach's geometry");
            }
            // TORCS closes every road track; so must the parser's geometry.
            assert!(t.summary().closure_error_m < 1.0, "{name}: {:?}", t.summary());
        }
        assert!(n > 0);
    }
}
