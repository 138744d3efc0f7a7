//! Annotation formats: COCO JSON, Ultralytics YOLO, Pascal VOC XML and CVAT 1.1 XML, each written in
//! the layout its tools read as is (and Datumaro imports):
//! - COCO: `annotations/instances_<subset>.json` beside `images/<subset>/`; `bbox` [x, y, w, h],
//!   pixels from the top-left (the store's convention); `attributes` {occluded, truncated, source}
//!   and, for model boxes, `score`.
//! - YOLO (Ultralytics): `data.yaml` (path, train, val, names), `images/<subset>/`,
//!   `labels/<subset>/<stem>.txt` (one per image, empty without boxes) with `class cx cy w h`,
//!   centre and size divided by the image's width and height, boxes clipped to the image
//!   (Ultralytics drops a label file with a coordinate outside [0, 1]). Darknet layouts
//!   (obj.names, obj.data) are still read.
//! - VOC: `Annotations/<stem>.xml`, `ImageSets/Main/<subset>.txt`, `JPEGImages/` with each image in
//!   its own format (a PNG stays a PNG: Datumaro and the VOC layout find images by stem, and
//!   `<filename>` names the file); `xmin ymin xmax ymax` are integer 1-based inclusive pixel
//!   corners: xmin = round(x) + 1, xmax = round(x + w), clipped to the image (a clipped box is
//!   truncated); `<occluded>`, `<truncated>`.
//! - CVAT 1.1 (for images): one task, `annotations.xml` and `images/`; `xtl ytl xbr ybr`, 0-based
//!   continuous corners: xbr = x + w; `occluded`, `source` (a person's box `manual`, the model's
//!   `auto`, ground truth `file`: it came from a log, not from CVAT) and a `truncated` checkbox
//!   attribute declared on every label.

use crate::store::Source;
use crate::{Error, Result};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Which format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Coco,
    Yolo,
    Voc,
    Cvat,
}

impl Format {
    pub fn parse(s: &str) -> Option<Format> {
        match s.to_ascii_lowercase().as_str() {
            "coco" => Some(Format::Coco),
            "yolo" | "ultralytics" => Some(Format::Yolo),
            "voc" | "pascal-voc" => Some(Format::Voc),
            "cvat" => Some(Format::Cvat),
            _ => None,
        }
    }
    /// The folder, inside an export, that holds the images of `subset`.
    pub fn image_folder(self, subset: &str) -> PathBuf {
        match self {
            Format::Coco | Format::Yolo => Path::new("images").join(subset),
            Format::Voc => PathBuf::from("JPEGImages"),
            Format::Cvat => PathBuf::from("images"),
        }
    }
    /// Whether the layout has subsets (train, val); a CVAT task has one.
    pub fn has_subsets(self) -> bool {
        self != Format::Cvat
    }
    pub fn name(self) -> &'static str {
        match self {
            Format::Coco => "coco",
            Format::Yolo => "yolo",
            Format::Voc => "voc",
            Format::Cvat => "cvat",
        }
    }
}

/// A set of annotated images, independent of the format.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Dataset {
    /// Class names; a box's class id is its label's index here.
    pub labels: Vec<String>,
    pub images: Vec<DsImage>,
    /// Subsets written even when empty (e.g. train and val), in this order; images name theirs.
    pub subsets: Vec<String>,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct DsImage {
    /// Numeric id where the format has one (COCO image id); else 0.
    pub id: i64,
    /// File name relative to the format's image folder of its subset.
    pub file: String,
    /// Subset (train, val; "" when the layout has none): from the layout on import.
    pub subset: String,
    /// Where the image file is: written to on export, found on import (None when absent).
    pub path: Option<PathBuf>,
    /// Image bytes to write on export.
    pub data: Option<Vec<u8>>,
    pub width: u32,
    pub height: u32,
    pub boxes: Vec<DsBox>,
    /// Extra fields written with the image (COCO only: where it came from).
    pub extra: BTreeMap<String, Value>,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct DsBox {
    pub id: i64,
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub label: String,
    pub score: Option<f64>,
    pub occluded: bool,
    pub truncated: bool,
    /// Who made the box, where the format records it (COCO attributes, CVAT `source`).
    pub source: Option<Source>,
}

/// The file an import read and the annotation files it found.
#[derive(Debug, Clone)]
pub struct Imported {
    pub dataset: Dataset,
    /// Annotation file each image's boxes came from (same order as `dataset.images`).
    pub origins: Vec<PathBuf>,
}

/// Shortest decimal that reads back as the same f64 (XML and text formats).
fn num(v: f64) -> String {
    if v == v.trunc() && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&apos;"),
            c => o.push(c),
        }
    }
    o
}

fn write_file(path: &Path, data: &[u8]) -> Result<()> {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).map_err(|e| Error::io(p, e))?;
    }
    std::fs::write(path, data).map_err(|e| Error::io(path, e))
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

fn label_index(labels: &[String]) -> HashMap<&str, usize> {
    labels.iter().enumerate().map(|(i, l)| (l.as_str(), i)).collect()
}

/// Writes the dataset into the folder `dir` (which must exist and be empty: the caller builds the
/// export in a temporary folder and renames it to `final_dir`, which YOLO's data.yaml names as its
/// `path`). `predictions`: COCO only, a results file per subset.
pub fn write(
    format: Format,
    ds: &Dataset,
    dir: &Path,
    final_dir: &Path,
    predictions: Option<&Dataset>,
) -> Result<()> {
    match format {
        Format::Coco => coco_write(ds, dir, predictions),
        Format::Yolo => yolo_write(ds, dir, final_dir),
        Format::Voc => voc_write(ds, dir),
        Format::Cvat => cvat_write(ds, dir),
    }?;
    write_images(format, ds, dir)
}

/// Reads annotations from `path` (a folder in the format's layout, or its annotation file).
pub fn read(format: Format, path: &Path) -> Result<Imported> {
    if !path.exists() {
        return Err(Error::NotFound(format!("{} does not exist", path.display())));
    }
    match format {
        Format::Coco => coco_read(path),
        Format::Yolo => yolo_read(path),
        Format::Voc => voc_read(path),
        Format::Cvat => cvat_read(path),
    }
}

/// The subset an image is written to: its own, or train.
fn subset_of(im: &DsImage) -> &str {
    if im.subset.is_empty() {
        "train"
    } else {
        &im.subset
    }
}

/// Every subset to write: the dataset's list, then any other an image names.
fn subsets(ds: &Dataset) -> Vec<String> {
    let mut out = ds.subsets.clone();
    for im in &ds.images {
        if !out.iter().any(|s| s == subset_of(im)) {
            out.push(subset_of(im).to_string());
        }
    }
    out
}

/// Where image `im` goes inside an export in `format`.
pub fn image_rel_path(format: Format, im: &DsImage) -> PathBuf {
    format.image_folder(subset_of(im)).join(&im.file)
}

fn write_images(format: Format, ds: &Dataset, dir: &Path) -> Result<()> {
    // Every subset's folder exists, empty or not: Ultralytics and Datumaro look for it.
    for s in subsets(ds) {
        let d = dir.join(format.image_folder(&s));
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    for im in &ds.images {
        if let Some(d) = &im.data {
            write_file(&dir.join(image_rel_path(format, im)), d)?;
        }
    }
    Ok(())
}

/// The part of a box inside a `w` x `h` image as corners (x0, y0, x1, y1), and whether any was
/// cut; None when nothing is left.
fn clip(b: &DsBox, w: u32, h: u32) -> Option<([f64; 4], bool)> {
    let (iw, ih) = (w as f64, h as f64);
    let c = [
        b.x.clamp(0.0, iw),
        b.y.clamp(0.0, ih),
        (b.x + b.w).clamp(0.0, iw),
        (b.y + b.h).clamp(0.0, ih),
    ];
    let cut = c != [b.x, b.y, b.x + b.w, b.y + b.h];
    (c[2] > c[0] && c[3] > c[1]).then_some((c, cut))
}

/// A YAML scalar that reads back as `s` whatever it holds.
fn yaml_str(s: &str) -> String {
    format!("'{}'", s.replace('\'', "''"))
}

/// Refuses an image name from an annotation file that would resolve outside the import folder
/// (absolute, `..`, a drive or root prefix): the store would keep that path and the review
/// server would later serve whatever file appears there.
fn confined(f: &Path, position: impl Into<String>, name: &str) -> Result<()> {
    use std::path::Component;
    let ok = !name.is_empty()
        && !name.contains('\0')
        && Path::new(name)
            .components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if ok {
        Ok(())
    } else {
        Err(Error::invalid(
            f,
            position,
            format!(
                "image file name {name:?} is absolute or leaves the import folder; expected a path inside it"
            ),
        ))
    }
}

/// The image file for `name` among candidate folders, if one exists.
fn find_image(cands: &[PathBuf]) -> Option<PathBuf> {
    cands.iter().find(|p| p.is_file()).cloned()
}

const IMAGE_EXTS: &[&str] = &["jpg", "png", "jpeg", "JPG", "PNG", "JPEG", "bmp"];

fn with_image_exts(stem: &Path) -> Vec<PathBuf> {
    IMAGE_EXTS.iter().map(|e| stem.with_extension(e)).collect()
}

// ---------------------------------------------------------------- COCO

fn coco_write(ds: &Dataset, dir: &Path, predictions: Option<&Dataset>) -> Result<()> {
    let idx = label_index(&ds.labels);
    let cat = |l: &str| idx[l] as i64 + 1;
    let categories: Vec<Value> = ds
        .labels
        .iter()
        .enumerate()
        .map(|(i, n)| json!({"id": i + 1, "name": n, "supercategory": ""}))
        .collect();
    for subset in subsets(ds) {
        let mut images = Vec::new();
        let mut anns = Vec::new();
        for im in ds.images.iter().filter(|i| subset_of(i) == subset) {
            let mut j = json!({"id": im.id, "file_name": im.file, "width": im.width, "height": im.height});
            for (k, v) in &im.extra {
                j[k] = v.clone();
            }
            images.push(j);
            for b in &im.boxes {
                let mut attrs = json!({"occluded": b.occluded, "truncated": b.truncated});
                if let Some(s) = b.source {
                    attrs["source"] = json!(s.as_str());
                }
                let mut a = json!({
                    "id": b.id, "image_id": im.id, "category_id": cat(&b.label),
                    "bbox": [b.x, b.y, b.w, b.h], "area": b.w * b.h, "iscrowd": 0, "segmentation": [],
                    "attributes": attrs,
                });
                if let Some(s) = b.score {
                    a["score"] = json!(s);
                }
                anns.push(a);
            }
        }
        let doc = json!({
            "info": {"description": "exported by vpd label", "version": env!("CARGO_PKG_VERSION")},
            "licenses": [],
            "categories": categories,
            "images": images,
            "annotations": anns,
        });
        write_file(
            &dir.join("annotations").join(format!("instances_{subset}.json")),
            serde_json::to_string_pretty(&doc).expect("json").as_bytes(),
        )?;
        if let Some(p) = predictions {
            // One results file per subset: pycocotools' loadRes takes only images of its ground truth.
            let res: Vec<Value> = p
                .images
                .iter()
                .filter(|i| subset_of(i) == subset)
                .flat_map(|im| {
                    im.boxes.iter().map(|b| {
                        json!({"image_id": im.id, "category_id": idx.get(b.label.as_str()).map(|i| *i as i64 + 1).unwrap_or(0),
                               "bbox": [b.x, b.y, b.w, b.h], "score": b.score.unwrap_or(1.0)})
                    })
                })
                .collect();
            write_file(
                &dir.join(format!("predictions_{subset}.json")),
                serde_json::to_string_pretty(&res).expect("json").as_bytes(),
            )?;
        }
    }
    Ok(())
}

fn coco_read(path: &Path) -> Result<Imported> {
    // A file, DIR/annotations.json, or DIR/annotations/instances_*.json (datumaro's layout).
    let mut files: Vec<(PathBuf, String)> = Vec::new();
    let root: PathBuf;
    if path.is_file() {
        root = path
            .parent()
            .and_then(|p| {
                if p.ends_with("annotations") {
                    p.parent()
                } else {
                    Some(p)
                }
            })
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let stem = path.file_stem().unwrap_or_default().to_string_lossy();
        let subset = stem.strip_prefix("instances_").unwrap_or("").to_string();
        files.push((path.to_path_buf(), subset));
    } else if path.join("annotations.json").is_file() {
        root = path.to_path_buf();
        files.push((path.join("annotations.json"), String::new()));
    } else {
        root = path.to_path_buf();
        let ad = path.join("annotations");
        let rd = std::fs::read_dir(&ad).map_err(|e| Error::io(&ad, e))?;
        let mut all: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "json"))
            .collect();
        all.sort();
        let inst: Vec<PathBuf> = all
            .iter()
            .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("instances_"))
            .cloned()
            .collect();
        for f in if inst.is_empty() { all } else { inst } {
            let stem = f.file_stem().unwrap().to_string_lossy().into_owned();
            let subset = stem.strip_prefix("instances_").unwrap_or("").to_string();
            files.push((f, subset));
        }
        if files.is_empty() {
            return Err(Error::NotFound(format!(
                "{}: no annotations.json and no annotations/*.json",
                path.display()
            )));
        }
    }
    let mut ds = Dataset::default();
    let mut origins = Vec::new();
    for (f, subset) in files {
        let text = read_text(&f)?;
        let doc: Value = serde_json::from_str(&text).map_err(|e| {
            Error::invalid(
                &f,
                format!("line {} column {}", e.line(), e.column()),
                format!("not JSON: {e}"),
            )
        })?;
        let Some(obj) = doc.as_object() else {
            return Err(Error::invalid(&f, "top level", "expected a COCO object with images, annotations, categories (a results list needs its ground truth)"));
        };
        let arr = |k: &str| -> Result<Vec<Value>> {
            match obj.get(k) {
                None => Ok(Vec::new()),
                Some(Value::Array(a)) => Ok(a.clone()),
                Some(_) => Err(Error::invalid(&f, format!("\"{k}\""), "expected an array")),
            }
        };
        let int = |v: &Value, what: &str, k: &str| -> Result<i64> {
            v.get(k)
                .and_then(|x| {
                    x.as_i64()
                        .or_else(|| x.as_f64().filter(|f| f.fract() == 0.0).map(|f| f as i64))
                })
                .ok_or_else(|| Error::invalid(&f, what.to_string(), format!("expected an integer \"{k}\"")))
        };
        let mut cats = HashMap::new();
        let mut cat_list: Vec<(i64, String)> = Vec::new();
        for (i, c) in arr("categories")?.iter().enumerate() {
            let id = int(c, &format!("category {}", i + 1), "id")?;
            let name = c.get("name").and_then(Value::as_str).ok_or_else(|| {
                Error::invalid(&f, format!("category id {id}"), "expected a string \"name\"")
            })?;
            cat_list.push((id, name.to_string()));
        }
        cat_list.sort();
        for (id, name) in cat_list {
            if !ds.labels.contains(&name) {
                ds.labels.push(name.clone());
            }
            cats.insert(id, name);
        }
        let mut idx = HashMap::new();
        for (i, im) in arr("images")?.iter().enumerate() {
            let id = int(im, &format!("image {}", i + 1), "id")?;
            let file = im.get("file_name").and_then(Value::as_str).ok_or_else(|| {
                Error::invalid(&f, format!("image id {id}"), "expected a string \"file_name\"")
            })?;
            confined(&f, format!("image id {id}"), file)?;
            let dim = |k: &str| im.get(k).and_then(Value::as_u64).unwrap_or(0) as u32;
            let rel = if subset.is_empty() {
                file.to_string()
            } else {
                format!("{subset}/{file}")
            };
            let path = find_image(&[
                root.join("images").join(&rel),
                root.join("images").join(file),
                root.join(file),
            ]);
            idx.insert(id, ds.images.len());
            ds.images.push(DsImage {
                id,
                file: file.to_string(),
                subset: subset.clone(),
                path,
                width: dim("width"),
                height: dim("height"),
                ..Default::default()
            });
            origins.push(f.clone());
        }
        for (i, a) in arr("annotations")?.iter().enumerate() {
            let id = a.get("id").and_then(Value::as_i64).unwrap_or(i as i64 + 1);
            let pos = format!("annotation id {id}");
            let image_id = int(a, &pos, "image_id")?;
            let Some(&ii) = idx.get(&image_id) else {
                return Err(Error::invalid(
                    &f,
                    pos,
                    format!("image_id {image_id} is not among \"images\""),
                ));
            };
            let Some(bbox) = a.get("bbox") else {
                tracing::warn!("{}: {pos}: no bbox, skipped", f.display());
                continue;
            };
            let v: Vec<f64> = bbox
                .as_array()
                .map(|b| b.iter().filter_map(Value::as_f64).collect())
                .unwrap_or_default();
            if v.len() != 4 || v.iter().any(|x| !x.is_finite()) {
                return Err(Error::invalid(
                    &f,
                    pos,
                    format!("expected \"bbox\": [x, y, w, h] of 4 numbers, got {bbox}"),
                ));
            }
            let cid = int(a, &pos, "category_id")?;
            let label = cats.get(&cid).cloned().ok_or_else(|| {
                Error::invalid(&f, &pos, format!("category_id {cid} is not among \"categories\""))
            })?;
            let score = a.get("score").and_then(Value::as_f64);
            // Datumaro's and vpd's attributes: booleans (or 0/1) and vpd's source names.
            let attrs = a.get("attributes");
            let flag = |k: &str| {
                attrs
                    .and_then(|t| t.get(k))
                    .is_some_and(|v| v.as_bool().unwrap_or(v.as_f64().is_some_and(|x| x != 0.0)))
            };
            let source = match attrs.and_then(|t| t.get("source")) {
                None => None,
                Some(v) => Some(v.as_str().and_then(Source::parse).ok_or_else(|| {
                    Error::invalid(
                        &f,
                        &pos,
                        format!("attributes.source {v}: expected \"person\", \"model\" or \"ground-truth\""),
                    )
                })?),
            };
            ds.images[ii].boxes.push(DsBox {
                id,
                x: v[0],
                y: v[1],
                w: v[2],
                h: v[3],
                label,
                score,
                occluded: flag("occluded"),
                truncated: flag("truncated"),
                source,
            });
        }
    }
    Ok(Imported { dataset: ds, origins })
}

// ---------------------------------------------------------------- YOLO

fn yolo_write(ds: &Dataset, dir: &Path, final_dir: &Path) -> Result<()> {
    let idx = label_index(&ds.labels);
    let subs = subsets(ds);
    let mut y = String::from("# Ultralytics YOLO dataset written by vpd label export. `path` is where it was\n# written: after a move, change it or delete the line (the folder of this file is then used).\n");
    let _ = writeln!(y, "path: {}", yaml_str(&final_dir.to_string_lossy()));
    for s in ["train", "val"] {
        if subs.iter().any(|x| x == s) {
            let _ = writeln!(y, "{s}: images/{s}");
        }
    }
    for s in subs.iter().filter(|s| !matches!(s.as_str(), "train" | "val")) {
        let _ = writeln!(y, "{}: {}", yaml_str(s), yaml_str(&format!("images/{s}")));
    }
    let _ = writeln!(y, "nc: {}\nnames:", ds.labels.len());
    for (i, l) in ds.labels.iter().enumerate() {
        let _ = writeln!(y, "  {i}: {}", yaml_str(l));
    }
    write_file(&dir.join("data.yaml"), y.as_bytes())?;
    for s in &subs {
        let d = dir.join("labels").join(s);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    for im in &ds.images {
        if im.width == 0 || im.height == 0 {
            return Err(Error::Usage(format!(
                "image {}: YOLO needs the image's size, which is unknown",
                im.file
            )));
        }
        let (iw, ih) = (im.width as f64, im.height as f64);
        let mut txt = String::new();
        for b in &im.boxes {
            let Some((c, _)) = clip(b, im.width, im.height) else {
                tracing::warn!("{}: box {} lies outside the image, not written", im.file, b.id);
                continue;
            };
            let _ = writeln!(
                txt,
                "{} {:.6} {:.6} {:.6} {:.6}",
                idx[b.label.as_str()],
                (c[0] + c[2]) / 2.0 / iw,
                (c[1] + c[3]) / 2.0 / ih,
                (c[2] - c[0]) / iw,
                (c[3] - c[1]) / ih
            );
        }
        let stem = Path::new(&im.file).with_extension("txt");
        write_file(&dir.join("labels").join(subset_of(im)).join(stem), txt.as_bytes())?;
    }
    Ok(())
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut entries: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            walk(&p, out)?;
        } else {
            out.push(p);
        }
    }
    Ok(())
}

/// The image beside a YOLO label file: same folder, or the mirrored images/ (labels/ ->
/// images/, Annotations/ -> Images/) folder.
fn yolo_image_for(txt: &Path, root: &Path) -> Option<PathBuf> {
    let mut cands = with_image_exts(&txt.with_extension(""));
    if let Ok(rel) = txt.strip_prefix(root) {
        let comps: Vec<String> = rel
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        for (from, to) in [("labels", "images"), ("Annotations", "Images")] {
            if let Some(i) = comps.iter().position(|c| c == from) {
                let mut c2 = comps.clone();
                c2[i] = to.to_string();
                let p: PathBuf = std::iter::once(root.to_path_buf())
                    .chain(c2.iter().map(PathBuf::from))
                    .collect();
                cands.extend(with_image_exts(&p.with_extension("")));
            }
        }
    }
    find_image(&cands)
}

fn parse_yolo_line(line: &str) -> Option<(usize, [f64; 4])> {
    let f: Vec<&str> = line.split_whitespace().collect();
    if f.len() != 5 {
        return None;
    }
    let c: usize = f[0].parse().ok()?;
    let mut v = [0.0; 4];
    for i in 0..4 {
        v[i] = f[i + 1].parse().ok().filter(|x: &f64| x.is_finite())?;
    }
    Some((c, v))
}

/// A YAML scalar: quoted ('' escapes a quote; "..." with backslash escapes) or plain.
fn yaml_scalar(s: &str) -> String {
    let s = s.trim();
    if let Some(q) = s.strip_prefix('\'').and_then(|q| q.strip_suffix('\'')) {
        q.replace("''", "'")
    } else if let Some(q) = s.strip_prefix('"').and_then(|q| q.strip_suffix('"')) {
        q.replace("\\\"", "\"").replace("\\\\", "\\")
    } else {
        // A plain scalar ends at a comment.
        s.split(" #").next().unwrap_or(s).trim().to_string()
    }
}

/// Splits a flow collection's body at top-level commas (not inside quotes).
fn yaml_flow_items(body: &str) -> Vec<String> {
    let (mut out, mut cur, mut quote) = (Vec::new(), String::new(), None);
    for c in body.chars() {
        match (quote, c) {
            (None, '\'' | '"') => {
                quote = Some(c);
                cur.push(c);
            }
            (Some(q), c) if c == q => {
                quote = None;
                cur.push(c);
            }
            (None, ',') => out.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    out.push(cur);
    out.into_iter().filter(|s| !s.trim().is_empty()).collect()
}

/// The class names of an Ultralytics data.yaml: `names` as a list (block `- a` or flow `[a, b]`)
/// or as a map from class id (block `0: a` or flow `{0: a}`), ids 0..n-1.
fn yaml_names(path: &Path, text: &str) -> Result<Vec<String>> {
    let lines: Vec<&str> = text.lines().collect();
    let Some(at) = lines.iter().position(|l| l.starts_with("names:")) else {
        return Err(Error::invalid(
            path,
            "top level",
            "expected a `names:` key (the class names)",
        ));
    };
    let pos = |i: usize| format!("line {}", i + 1);
    let inline = lines[at]["names:".len()..].trim();
    let mut entries: Vec<(usize, String)> = Vec::new();
    if inline.starts_with('[') || inline.starts_with('{') {
        let close = if inline.starts_with('[') { ']' } else { '}' };
        let body = inline[1..].trim_end();
        let Some(body) = body.strip_suffix(close) else {
            return Err(Error::invalid(
                path,
                pos(at),
                format!("expected `{close}` closing the names on one line"),
            ));
        };
        entries = yaml_flow_items(body).into_iter().map(|e| (at, e)).collect();
        if close == ']' {
            return Ok(entries.iter().map(|(_, e)| yaml_scalar(e)).collect());
        }
    } else if !inline.is_empty() && !inline.starts_with('#') {
        return Err(Error::invalid(
            path,
            pos(at),
            "expected `names:` followed by a list or a map",
        ));
    } else {
        for (i, l) in lines.iter().enumerate().skip(at + 1) {
            let t = l.trim();
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            if !l.starts_with(' ') && !l.starts_with('-') {
                break;
            }
            entries.push((i, t.to_string()));
        }
        if entries.iter().all(|(_, e)| e.starts_with("- ") || e == "-") {
            return Ok(entries.iter().map(|(_, e)| yaml_scalar(&e[1..])).collect());
        }
    }
    let mut by_id: BTreeMap<usize, String> = BTreeMap::new();
    for (i, e) in &entries {
        let parsed = e
            .split_once(':')
            .and_then(|(k, v)| Some((k.trim().parse::<usize>().ok()?, yaml_scalar(v))));
        let Some((k, v)) = parsed else {
            return Err(Error::invalid(
                path,
                pos(*i),
                format!("expected `ID: name` under names, got {e:?}"),
            ));
        };
        by_id.insert(k, v);
    }
    if by_id.keys().copied().ne(0..by_id.len()) {
        return Err(Error::invalid(
            path,
            pos(at),
            "expected class ids 0..n-1 under names",
        ));
    }
    Ok(by_id.into_values().collect())
}

fn yolo_read(path: &Path) -> Result<Imported> {
    let root = if path.is_file() {
        path.parent().unwrap_or(Path::new(".")).to_path_buf()
    } else {
        path.to_path_buf()
    };
    // Ultralytics (data.yaml) or Darknet (obj.names) class names.
    let yaml_path = root.join("data.yaml");
    let names_path = root.join("obj.names");
    let names_file = if yaml_path.is_file() {
        "data.yaml"
    } else {
        "obj.names"
    };
    let labels: Vec<String> = if yaml_path.is_file() {
        yaml_names(&yaml_path, &read_text(&yaml_path)?)?
    } else if names_path.is_file() {
        read_text(&names_path)?
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(String::from)
            .collect()
    } else {
        return Err(Error::NotFound(format!(
            "{}: no data.yaml (Ultralytics) or obj.names (Darknet) with the class names",
            root.display()
        )));
    };
    let mut files = Vec::new();
    walk(&root, &mut files)?;
    let lists = ["obj.names", "train.txt", "valid.txt", "val.txt", "test.txt"];
    let mut ds = Dataset {
        labels: labels.clone(),
        ..Default::default()
    };
    let mut origins = Vec::new();
    for f in files {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        if !name.ends_with(".txt") || (f.parent() == Some(root.as_path()) && lists.contains(&name.as_str())) {
            continue;
        }
        let text = read_text(&f)?;
        let image = yolo_image_for(&f, &root);
        let parses = text
            .lines()
            .filter(|l| !l.trim().is_empty())
            .all(|l| parse_yolo_line(l).is_some());
        let Some(image) = image else {
            if parses && !text.trim().is_empty() {
                return Err(Error::invalid(
                    &f,
                    "file",
                    "no image beside this labels file (its size is needed to convert the normalised boxes)",
                ));
            }
            tracing::debug!("{}: not a YOLO labels file, skipped", f.display());
            continue;
        };
        let data = std::fs::read(&image).map_err(|e| Error::io(&image, e))?;
        let (w, h, _) = crate::logs::probe(&data, &|| image.display().to_string())?;
        // labels/<subset>/x.txt (Ultralytics) names its subset.
        let rel: Vec<String> = f
            .strip_prefix(&root)
            .unwrap_or(&f)
            .components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect();
        let subset = match rel.iter().position(|c| c == "labels") {
            Some(i) if i + 2 < rel.len() => rel[i + 1].clone(),
            _ => String::new(),
        };
        let mut im = DsImage {
            file: image
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            subset,
            path: Some(image.clone()),
            width: w,
            height: h,
            ..Default::default()
        };
        for (ln, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let Some((c, v)) = parse_yolo_line(line) else {
                return Err(Error::invalid(
                    &f,
                    format!("line {}", ln + 1),
                    format!("expected `class cx cy w h` (an integer and 4 numbers), got {line:?}"),
                ));
            };
            let label = labels.get(c).cloned().ok_or_else(|| {
                Error::invalid(
                    &f,
                    format!("line {}", ln + 1),
                    format!("class {c} is not in {names_file} ({} names)", labels.len()),
                )
            })?;
            let (iw, ih) = (w as f64, h as f64);
            im.boxes.push(DsBox {
                id: ln as i64 + 1,
                x: (v[0] - v[2] / 2.0) * iw,
                y: (v[1] - v[3] / 2.0) * ih,
                w: v[2] * iw,
                h: v[3] * ih,
                label,
                ..Default::default()
            });
        }
        ds.images.push(im);
        origins.push(f);
    }
    Ok(Imported { dataset: ds, origins })
}

// ---------------------------------------------------------------- VOC

fn voc_write(ds: &Dataset, dir: &Path) -> Result<()> {
    let mut lists: BTreeMap<String, String> = subsets(ds).into_iter().map(|s| (s, String::new())).collect();
    for im in &ds.images {
        let mut x = String::new();
        let _ = writeln!(x, "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<annotation>");
        let _ = writeln!(
            x,
            "  <folder>JPEGImages</folder>\n  <filename>{}</filename>",
            esc(&im.file)
        );
        let _ = writeln!(
            x,
            "  <size>\n    <width>{}</width>\n    <height>{}</height>\n    <depth>3</depth>\n  </size>",
            im.width, im.height
        );
        let _ = writeln!(x, "  <segmented>0</segmented>");
        for b in &im.boxes {
            // Integer pixels, 1-based, inclusive: the pixels the box covers.
            let (x0, y0) = ((b.x.round() + 1.0).max(1.0), (b.y.round() + 1.0).max(1.0));
            let (mut x1, mut y1) = ((b.x + b.w).round(), (b.y + b.h).round());
            let mut cut = x0 > b.x.round() + 1.0 || y0 > b.y.round() + 1.0;
            if im.width > 0 && im.height > 0 {
                cut |= x1 > im.width as f64 || y1 > im.height as f64;
                x1 = x1.min(im.width as f64);
                y1 = y1.min(im.height as f64);
            }
            // A box thinner than a pixel still covers one.
            let (x1, y1) = (x1.max(x0), y1.max(y0));
            let _ = writeln!(
                x,
                "  <object>\n    <name>{}</name>\n    <pose>Unspecified</pose>\n    <truncated>{}</truncated>\n    <occluded>{}</occluded>\n    <difficult>0</difficult>",
                esc(&b.label),
                (b.truncated || cut) as u8,
                b.occluded as u8
            );
            let _ = writeln!(
                x,
                "    <bndbox>\n      <xmin>{x0}</xmin>\n      <ymin>{y0}</ymin>\n      <xmax>{x1}</xmax>\n      <ymax>{y1}</ymax>\n    </bndbox>\n  </object>"
            );
        }
        x.push_str("</annotation>\n");
        let stem = Path::new(&im.file).with_extension("");
        write_file(
            &dir.join("Annotations").join(stem.with_extension("xml")),
            x.as_bytes(),
        )?;
        let _ = writeln!(
            lists.entry(subset_of(im).to_string()).or_default(),
            "{}",
            stem.display()
        );
    }
    for (s, list) in lists {
        write_file(
            &dir.join("ImageSets/Main").join(format!("{s}.txt")),
            list.as_bytes(),
        )?;
    }
    let mut lm = String::from("# label:color_rgb:parts:actions\n");
    for l in &ds.labels {
        let _ = writeln!(lm, "{l}:::");
    }
    write_file(&dir.join("labelmap.txt"), lm.as_bytes())
}

fn child<'a>(n: roxmltree::Node<'a, 'a>, name: &str) -> Option<roxmltree::Node<'a, 'a>> {
    n.children().find(|c| c.has_tag_name(name))
}

fn child_text<'a>(n: roxmltree::Node<'a, 'a>, name: &str) -> Option<&'a str> {
    child(n, name).and_then(|c| c.text()).map(str::trim)
}

fn parse_xml<'a>(path: &Path, text: &'a str) -> Result<roxmltree::Document<'a>> {
    roxmltree::Document::parse(text).map_err(|e| {
        let p = e.pos();
        Error::invalid(
            path,
            format!("line {} column {}", p.row, p.col),
            format!("not well-formed XML: {e}"),
        )
    })
}

fn line_of(doc: &roxmltree::Document, n: roxmltree::Node) -> String {
    format!("line {}", doc.text_pos_at(n.range().start).row)
}

fn voc_read(path: &Path) -> Result<Imported> {
    let (root, files) = if path.is_file() {
        (
            path.parent()
                .and_then(Path::parent)
                .unwrap_or(Path::new("."))
                .to_path_buf(),
            vec![path.to_path_buf()],
        )
    } else {
        let ad = path.join("Annotations");
        let mut v = Vec::new();
        walk(&ad, &mut v)?;
        (
            path.to_path_buf(),
            v.into_iter()
                .filter(|p| p.extension().is_some_and(|e| e == "xml"))
                .collect(),
        )
    };
    let mut ds = Dataset::default();
    let lm = root.join("labelmap.txt");
    if lm.is_file() {
        for l in read_text(&lm)?.lines() {
            let l = l.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            ds.labels.push(l.split(':').next().unwrap_or(l).to_string());
        }
    }
    // ImageSets/Main/<subset>.txt: the stems of each subset's images.
    let mut subset_of_stem: HashMap<String, String> = HashMap::new();
    let sets = root.join("ImageSets/Main");
    if sets.is_dir() {
        let mut lists = Vec::new();
        walk(&sets, &mut lists)?;
        for l in lists.iter().filter(|p| p.extension().is_some_and(|e| e == "txt")) {
            let subset = l.file_stem().unwrap_or_default().to_string_lossy().into_owned();
            // Per-class lists (car_train.txt) hold "stem 1"; a subset's list holds stems alone.
            for line in read_text(l)?.lines() {
                let mut it = line.split_whitespace();
                if let (Some(stem), None) = (it.next(), it.next()) {
                    subset_of_stem.entry(stem.to_string()).or_insert(subset.clone());
                }
            }
        }
    }
    let mut origins = Vec::new();
    for f in files {
        let text = read_text(&f)?;
        let doc = parse_xml(&f, &text)?;
        let ann = doc.root_element();
        if !ann.has_tag_name("annotation") {
            return Err(Error::invalid(
                &f,
                line_of(&doc, ann),
                format!("expected <annotation>, found <{}>", ann.tag_name().name()),
            ));
        }
        let file = child_text(ann, "filename")
            .map(String::from)
            .unwrap_or_else(|| f.file_stem().unwrap().to_string_lossy().into_owned() + ".jpg");
        let fnode = child(ann, "filename").unwrap_or(ann);
        confined(&f, format!("<filename> ({})", line_of(&doc, fnode)), &file)?;
        let size = child(ann, "size");
        let dim = |k: &str| {
            size.and_then(|s| child_text(s, k))
                .and_then(|t| t.parse::<f64>().ok())
                .unwrap_or(0.0) as u32
        };
        let jp = root.join("JPEGImages");
        let mut cands = vec![jp.join(&file)];
        cands.extend(with_image_exts(&jp.join(Path::new(&file).with_extension(""))));
        let stem = f.file_stem().unwrap_or_default().to_string_lossy().into_owned();
        let mut im = DsImage {
            file: file.clone(),
            subset: subset_of_stem.get(&stem).cloned().unwrap_or_default(),
            path: find_image(&cands),
            width: dim("width"),
            height: dim("height"),
            ..Default::default()
        };
        for (k, obj) in ann.children().filter(|c| c.has_tag_name("object")).enumerate() {
            let pos = format!("<object> {} ({})", k + 1, line_of(&doc, obj));
            let name = child_text(obj, "name")
                .ok_or_else(|| Error::invalid(&f, &pos, "expected a <name>"))?
                .to_string();
            let bb = child(obj, "bndbox").ok_or_else(|| Error::invalid(&f, &pos, "expected a <bndbox>"))?;
            let mut c = [0.0; 4];
            for (i, tag) in ["xmin", "ymin", "xmax", "ymax"].iter().enumerate() {
                let t = child_text(bb, tag)
                    .ok_or_else(|| Error::invalid(&f, &pos, format!("expected <bndbox><{tag}>")))?;
                c[i] = t
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| Error::invalid(&f, &pos, format!("<{tag}> {t:?} is not a number")))?;
            }
            if !ds.labels.contains(&name) {
                ds.labels.push(name.clone());
            }
            let flag = |tag: &str| -> Result<bool> {
                match child_text(obj, tag) {
                    None | Some("") => Ok(false),
                    Some(t) => match t.parse::<f64>() {
                        Ok(v) if v == 0.0 || v == 1.0 => Ok(v == 1.0),
                        _ => Err(Error::invalid(
                            &f,
                            &pos,
                            format!("<{tag}> {t:?}: expected 0 or 1"),
                        )),
                    },
                }
            };
            // 1-based inclusive corners.
            im.boxes.push(DsBox {
                id: k as i64 + 1,
                x: c[0] - 1.0,
                y: c[1] - 1.0,
                w: c[2] - c[0] + 1.0,
                h: c[3] - c[1] + 1.0,
                label: name,
                occluded: flag("occluded")?,
                truncated: flag("truncated")?,
                ..Default::default()
            });
        }
        ds.images.push(im);
        origins.push(f);
    }
    Ok(Imported { dataset: ds, origins })
}

// ---------------------------------------------------------------- CVAT

/// CVAT's name for who made a box.
fn cvat_source(s: Option<Source>) -> &'static str {
    match s {
        Some(Source::Model) => "auto",
        Some(Source::GroundTruth) => "file",
        Some(Source::Person) | None => "manual",
    }
}

fn cvat_write(ds: &Dataset, dir: &Path) -> Result<()> {
    let mut x = String::from("<?xml version=\"1.0\" encoding=\"utf-8\"?>\n<annotations>\n  <version>1.1</version>\n  <meta>\n    <task>\n");
    let _ = writeln!(
        x,
        "      <size>{}</size>\n      <mode>annotation</mode>\n      <labels>",
        ds.images.len()
    );
    for l in &ds.labels {
        let _ = writeln!(
            x,
            "        <label>\n          <name>{}</name>\n          <type>rectangle</type>\n          <attributes>\n            <attribute>\n              <name>truncated</name>\n              <mutable>True</mutable>\n              <input_type>checkbox</input_type>\n              <default_value>false</default_value>\n              <values>false\ntrue</values>\n            </attribute>\n          </attributes>\n        </label>",
            esc(l)
        );
    }
    x.push_str("      </labels>\n    </task>\n  </meta>\n");
    for (i, im) in ds.images.iter().enumerate() {
        let _ = writeln!(
            x,
            "  <image id=\"{i}\" name=\"{}\" width=\"{}\" height=\"{}\">",
            esc(&im.file),
            im.width,
            im.height
        );
        for b in &im.boxes {
            let _ = writeln!(
                x,
                "    <box label=\"{}\" source=\"{}\" occluded=\"{}\" xtl=\"{}\" ytl=\"{}\" xbr=\"{}\" ybr=\"{}\" z_order=\"0\">\n      <attribute name=\"truncated\">{}</attribute>\n    </box>",
                esc(&b.label),
                cvat_source(b.source),
                b.occluded as u8,
                num(b.x),
                num(b.y),
                num(b.x + b.w),
                num(b.y + b.h),
                b.truncated
            );
        }
        x.push_str("  </image>\n");
    }
    x.push_str("</annotations>\n");
    write_file(&dir.join("annotations.xml"), x.as_bytes())
}

fn attr_f64(f: &Path, doc: &roxmltree::Document, n: roxmltree::Node, k: &str, pos: &str) -> Result<f64> {
    let t = n.attribute(k).ok_or_else(|| {
        Error::invalid(
            f,
            format!("{pos} ({})", line_of(doc, n)),
            format!("expected attribute {k}"),
        )
    })?;
    t.trim()
        .parse::<f64>()
        .ok()
        .filter(|v| v.is_finite())
        .ok_or_else(|| {
            Error::invalid(
                f,
                format!("{pos} ({})", line_of(doc, n)),
                format!("{k}={t:?} is not a number"),
            )
        })
}

fn cvat_read(path: &Path) -> Result<Imported> {
    let (root, files) = if path.is_file() {
        (
            path.parent().unwrap_or(Path::new(".")).to_path_buf(),
            vec![path.to_path_buf()],
        )
    } else {
        let rd = std::fs::read_dir(path).map_err(|e| Error::io(path, e))?;
        let mut v: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "xml"))
            .collect();
        v.sort();
        if v.is_empty() {
            return Err(Error::NotFound(format!("{}: no CVAT .xml file", path.display())));
        }
        (path.to_path_buf(), v)
    };
    let mut ds = Dataset::default();
    let mut origins = Vec::new();
    for f in files {
        let text = read_text(&f)?;
        let doc = parse_xml(&f, &text)?;
        let top = doc.root_element();
        if !top.has_tag_name("annotations") {
            return Err(Error::invalid(
                &f,
                line_of(&doc, top),
                format!("expected <annotations>, found <{}>", top.tag_name().name()),
            ));
        }
        let task = child(top, "meta").and_then(|m| child(m, "task").or_else(|| child(m, "project")));
        if let Some(task) = task {
            for l in task.descendants().filter(|n| n.has_tag_name("label")) {
                if let Some(n) = child_text(l, "name") {
                    if !ds.labels.iter().any(|x| x == n) {
                        ds.labels.push(n.to_string());
                    }
                }
            }
        }
        let add_label = |ds: &mut Dataset, l: &str| {
            if !ds.labels.iter().any(|x| x == l) {
                ds.labels.push(l.to_string());
            }
        };
        let img_path = |name: &str, subset: Option<&str>| {
            let mut c = Vec::new();
            if let Some(s) = subset {
                c.push(root.join("images").join(s).join(name));
            }
            c.push(root.join("images").join(name));
            c.push(root.join(name));
            find_image(&c)
        };
        let box_of = |b: roxmltree::Node, pos: &str, id: i64| -> Result<DsBox> {
            let label = b.attribute("label").unwrap_or("").to_string();
            let xtl = attr_f64(&f, &doc, b, "xtl", pos)?;
            let ytl = attr_f64(&f, &doc, b, "ytl", pos)?;
            let xbr = attr_f64(&f, &doc, b, "xbr", pos)?;
            let ybr = attr_f64(&f, &doc, b, "ybr", pos)?;
            let source = match b.attribute("source") {
                None => None,
                Some("manual") => Some(Source::Person),
                Some("auto" | "semi-auto") => Some(Source::Model),
                Some("file") => Some(Source::GroundTruth),
                // CVAT's other kinds (consensus, ...) are a person's work as far as vpd goes.
                Some(_) => Some(Source::Person),
            };
            let truncated = b
                .children()
                .find(|c| c.has_tag_name("attribute") && c.attribute("name") == Some("truncated"))
                .and_then(|c| c.text())
                .is_some_and(|t| matches!(t.trim(), "true" | "True" | "1"));
            Ok(DsBox {
                id,
                x: xtl,
                y: ytl,
                w: xbr - xtl,
                h: ybr - ytl,
                label,
                occluded: b.attribute("occluded") == Some("1"),
                truncated,
                source,
                ..Default::default()
            })
        };
        for (i, im) in top.children().filter(|c| c.has_tag_name("image")).enumerate() {
            let name = im.attribute("name").ok_or_else(|| {
                Error::invalid(
                    &f,
                    format!("<image> {} ({})", i + 1, line_of(&doc, im)),
                    "expected attribute name",
                )
            })?;
            let subset = im.attribute("subset");
            let at = format!("<image> {} ({})", i + 1, line_of(&doc, im));
            confined(&f, &at, name)?;
            if let Some(s) = subset {
                confined(&f, &at, s)?;
            }
            let dim = |k| im.attribute(k).and_then(|v| v.parse::<u32>().ok()).unwrap_or(0);
            let file = match subset {
                Some(s) => format!("{s}/{name}"),
                None => name.to_string(),
            };
            let mut d = DsImage {
                id: im
                    .attribute("id")
                    .and_then(|v| v.parse().ok())
                    .unwrap_or(i as i64),
                file,
                path: img_path(name, subset),
                width: dim("width"),
                height: dim("height"),
                ..Default::default()
            };
            for (k, b) in im.children().filter(|c| c.has_tag_name("box")).enumerate() {
                let bx = box_of(b, &format!("<image name={name:?}> <box> {}", k + 1), k as i64 + 1)?;
                add_label(&mut ds, &bx.label);
                d.boxes.push(bx);
            }
            ds.images.push(d);
            origins.push(f.clone());
        }
        // Video tasks: tracks of boxes per frame; a box with outside="1" ends the track there.
        let orig = task.and_then(|t| child(t, "original_size"));
        let odim = |k| {
            orig.and_then(|o| child_text(o, k))
                .and_then(|v| v.parse::<u32>().ok())
                .unwrap_or(0)
        };
        let mut frames: BTreeMap<i64, usize> = BTreeMap::new();
        for (ti, tr) in top.children().filter(|c| c.has_tag_name("track")).enumerate() {
            let label = tr.attribute("label").unwrap_or("").to_string();
            for (k, b) in tr.children().filter(|c| c.has_tag_name("box")).enumerate() {
                if b.attribute("outside") == Some("1") {
                    continue;
                }
                let pos = format!("<track> {} <box> {}", ti + 1, k + 1);
                let frame: i64 = b.attribute("frame").and_then(|v| v.parse().ok()).ok_or_else(|| {
                    Error::invalid(
                        &f,
                        format!("{pos} ({})", line_of(&doc, b)),
                        "expected an integer attribute frame",
                    )
                })?;
                let ii = *frames.entry(frame).or_insert_with(|| {
                    let stem = format!("frame_{frame:06}");
                    let path = find_image(&with_image_exts(&root.join("images").join(&stem)));
                    let file = path
                        .as_ref()
                        .and_then(|p| p.file_name())
                        .map(|n| n.to_string_lossy().into_owned())
                        .unwrap_or(stem + ".png");
                    ds.images.push(DsImage {
                        id: frame,
                        file,
                        path,
                        width: odim("width"),
                        height: odim("height"),
                        ..Default::default()
                    });
                    origins.push(f.clone());
                    ds.images.len() - 1
                });
                let mut bx = box_of(b, &pos, (ti * 100000 + k) as i64 + 1)?;
                bx.label = label.clone();
                add_label(&mut ds, &label);
                ds.images[ii].boxes.push(bx);
            }
        }
    }
    Ok(Imported { dataset: ds, origins })
}

#[cfg(test)]
#[path = "../../../tests/fixtures/paths.rs"]
mod fixture_paths;

#[cfg(test)]
mod tests {
    use super::*;

    // Other projects' test material: committed in tests/fixtures, and in ../shared/external.
    const DATUMARO: &str = "annotations/datumaro/tests/assets";

    fn sample() -> Dataset {
        let mut png = Vec::new();
        image::RgbImage::new(64, 48)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        Dataset {
            labels: vec!["car".into(), "truck & bus".into()],
            images: vec![
                DsImage {
                    id: 3,
                    file: "a.png".into(),
                    data: Some(png.clone()),
                    width: 64,
                    height: 48,
                    boxes: vec![
                        DsBox {
                            id: 1,
                            x: 0.0,
                            y: 0.0,
                            w: 10.25,
                            h: 7.5,
                            label: "car".into(),
                            score: Some(0.75),
                            occluded: true,
                            source: Some(Source::Model),
                            ..Default::default()
                        },
                        DsBox {
                            id: 2,
                            x: 33.3,
                            y: 12.7,
                            w: 30.7,
                            h: 35.3,
                            label: "truck & bus".into(),
                            truncated: true,
                            source: Some(Source::GroundTruth),
                            ..Default::default()
                        },
                    ],
                    ..Default::default()
                },
                DsImage {
                    id: 4,
                    file: "b.png".into(),
                    subset: "val".into(),
                    data: Some(png),
                    width: 64,
                    height: 48,
                    ..Default::default()
                },
            ],
            subsets: vec!["train".into(), "val".into()],
        }
    }

    #[test]
    fn round_trip_each_format_within_half_a_pixel() {
        for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
            let dir = tempfile::tempdir().unwrap();
            let ds = sample();
            write(f, &ds, dir.path(), dir.path(), None).unwrap();
            let back = read(f, dir.path()).unwrap().dataset;
            assert_eq!(back.labels, ds.labels, "{f:?}");
            assert_eq!(back.images.len(), 2, "{f:?}");
            for im in &ds.images {
                let b = back
                    .images
                    .iter()
                    .find(|b| b.file.ends_with(&im.file))
                    .unwrap_or_else(|| panic!("{f:?} {}", im.file));
                assert!(b.path.is_some(), "{f:?}: image file found");
                assert_eq!((b.width, b.height), (im.width, im.height));
                assert_eq!(b.boxes.len(), im.boxes.len(), "{f:?}");
                if f.has_subsets() {
                    assert_eq!(b.subset, subset_of(im), "{f:?}: {}", im.file);
                }
                for (x, y) in im.boxes.iter().zip(&b.boxes) {
                    assert_eq!(x.label, y.label);
                    // Corners: VOC holds whole pixels, YOLO 6 decimals of the image size.
                    let corners = |b: &DsBox| [b.x, b.y, b.x + b.w, b.y + b.h];
                    for (p, q) in corners(x).into_iter().zip(corners(y)) {
                        assert!((p - q).abs() <= 0.5, "{f:?}: {x:?} vs {y:?}");
                        if matches!(f, Format::Coco | Format::Cvat) {
                            assert!((p - q).abs() < 1e-9, "{f:?} is exact: {x:?} vs {y:?}");
                        }
                    }
                    // What each format holds besides the box.
                    let (occ, trunc, source, score) = match f {
                        Format::Coco => (true, true, true, true),
                        Format::Cvat => (true, true, true, false),
                        Format::Voc => (true, true, false, false),
                        Format::Yolo => (false, false, false, false),
                    };
                    if occ {
                        assert_eq!(x.occluded, y.occluded, "{f:?}");
                    }
                    if trunc {
                        assert_eq!(x.truncated, y.truncated, "{f:?}");
                    }
                    if source {
                        assert_eq!(x.source, y.source, "{f:?}");
                    }
                    if score {
                        assert_eq!(x.score, y.score, "{f:?}");
                    }
                }
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 24, ..Default::default() })]
        /// Any box of at least a pixel inside any image size survives every format within half a
        /// pixel. (VOC holds whole pixels and a box of at least one: a narrower box comes back a
        /// pixel wide, up to a pixel off.)
        #[test]
        fn any_box_round_trips(iw in 8u32..4000, ih in 8u32..3000, fx in 0.0f64..0.9, fy in 0.0f64..0.9, fw in 0.01f64..0.1, fh in 0.01f64..0.1) {
            let (x, y) = (fx * iw as f64, fy * ih as f64);
            let (w, h) = ((fw * iw as f64).max(1.0), (fh * ih as f64).max(1.0));
            let ds = Dataset {
                labels: vec!["car".into()],
                images: vec![DsImage { id: 1, file: "a.png".into(), width: iw, height: ih,
                    boxes: vec![DsBox { id: 1, x, y, w, h, label: "car".into(), ..Default::default() }], ..Default::default() }],
                ..Default::default()
            };
            for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
                let dir = tempfile::tempdir().unwrap();
                let mut png = Vec::new();
                image::RgbImage::new(iw, ih).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
                let mut d2 = ds.clone();
                d2.images[0].data = Some(png);
                write(f, &d2, dir.path(), dir.path(), None).unwrap();
                let back = read(f, dir.path()).unwrap().dataset;
                let b = &back.images[0].boxes[0];
                // Corners within half a pixel (VOC's whole pixels, YOLO clipped to the image).
                for (p, q) in [(x, b.x), (y, b.y), ((x + w).min(iw as f64), b.x + b.w), ((y + h).min(ih as f64), b.y + b.h)] {
                    proptest::prop_assert!((p - q).abs() <= 0.5, "{:?}: {} vs {}", f, p, q);
                }
            }
        }
    }

    #[test]
    fn each_format_has_its_own_convention() {
        let dir = tempfile::tempdir().unwrap();
        let mut ds = sample();
        ds.images.truncate(1);
        ds.images[0].boxes.truncate(1);
        ds.images[0].boxes[0] = DsBox {
            id: 1,
            x: 4.0,
            y: 8.0,
            w: 16.0,
            h: 24.0,
            label: "car".into(),
            ..Default::default()
        };
        for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
            let d = dir.path().join(f.name());
            write(f, &ds, &d, &d, None).unwrap();
        }
        let coco: Value = serde_json::from_str(
            &read_text(&dir.path().join("coco/annotations/instances_train.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(coco["annotations"][0]["bbox"], json!([4.0, 8.0, 16.0, 24.0]));
        assert!(dir.path().join("coco/images/train/a.png").is_file());
        let yolo = read_text(&dir.path().join("yolo/labels/train/a.txt")).unwrap();
        assert_eq!(yolo.trim(), "0 0.187500 0.416667 0.250000 0.500000");
        assert!(dir.path().join("yolo/images/train/a.png").is_file());
        let yaml = read_text(&dir.path().join("yolo/data.yaml")).unwrap();
        assert!(
            yaml.contains("train: images/train\n") && yaml.contains("  1: 'truck & bus'\n"),
            "{yaml}"
        );
        assert_eq!(
            yaml_names(Path::new("data.yaml"), &yaml).unwrap(),
            vec!["car".to_string(), "truck & bus".into()]
        );
        let voc = read_text(&dir.path().join("voc/Annotations/a.xml")).unwrap();
        assert!(
            voc.contains("<xmin>5</xmin>")
                && voc.contains("<ymin>9</ymin>")
                && voc.contains("<xmax>20</xmax>")
                && voc.contains("<ymax>32</ymax>"),
            "{voc}"
        );
        let cvat = read_text(&dir.path().join("cvat/annotations.xml")).unwrap();
        assert!(cvat.contains(r#"xtl="4" ytl="8" xbr="20" ybr="32""#), "{cvat}");
    }

    #[test]
    fn ultralytics_names_in_each_yaml_form() {
        let p = Path::new("data.yaml");
        let want = vec!["car".to_string(), "it's".into(), "a: b".into()];
        for y in [
            "path: x\nnames: [car, \"it's\", 'a: b']\n",
            "names: {0: car, 1: \"it's\", 2: 'a: b'}\n",
            "names:\n  - car\n  - \"it's\"\n  - 'a: b'\nnc: 3\n",
            "names:\n  2: 'a: b'\n  0: car # the lead car\n  1: 'it''s'\ntrain: images/train\n",
        ] {
            assert_eq!(yaml_names(p, y).unwrap(), want, "{y}");
        }
        let e = yaml_names(p, "names:\n  0: car\n  2: bus\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("data.yaml: line 1") && e.contains("0..n-1"), "{e}");
        let e = yaml_names(p, "train: a\n").unwrap_err().to_string();
        assert!(e.contains("`names:`"), "{e}");
    }

    #[test]
    fn voc_writes_whole_pixels_inside_the_image() {
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset {
            labels: vec!["car".into()],
            images: vec![DsImage {
                id: 1,
                file: "a.png".into(),
                width: 64,
                height: 48,
                boxes: vec![
                    DsBox {
                        x: 10.4,
                        y: 5.6,
                        w: 20.3,
                        h: 10.0,
                        label: "car".into(),
                        occluded: true,
                        ..Default::default()
                    },
                    DsBox {
                        x: -3.0,
                        y: 40.0,
                        w: 20.0,
                        h: 20.0,
                        label: "car".into(),
                        ..Default::default()
                    },
                ],
                ..Default::default()
            }],
            ..Default::default()
        };
        write(Format::Voc, &ds, dir.path(), dir.path(), None).unwrap();
        let x = read_text(&dir.path().join("Annotations/a.xml")).unwrap();
        let tags = |t: &str| -> Vec<String> {
            x.match_indices(&format!("<{t}>"))
                .map(|(i, _)| x[i + t.len() + 2..].split('<').next().unwrap().to_string())
                .collect()
        };
        assert_eq!(tags("xmin"), ["11", "1"]);
        assert_eq!(tags("ymin"), ["7", "41"]);
        assert_eq!(tags("xmax"), ["31", "17"]);
        assert_eq!(tags("ymax"), ["16", "48"]);
        assert_eq!(tags("occluded"), ["1", "0"]);
        assert_eq!(tags("truncated"), ["0", "1"], "the clipped box is truncated");
        assert!(read_text(&dir.path().join("ImageSets/Main/train.txt")).unwrap() == "a\n");
    }

    fn copy_dir(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            let t = to.join(e.file_name());
            if e.file_type().unwrap().is_dir() {
                copy_dir(&e.path(), &t);
            } else {
                std::fs::copy(e.path(), &t).unwrap();
            }
        }
    }

    /// Variants of a file as a hostile user makes them: truncated at about 40 points, a byte
    /// replaced by a delimiter or garbage at as many, and each of its first numbers replaced by
    /// ones that do not fit (overflow, negative, infinite, not a number).
    fn hostile_variants(bytes: &[u8]) -> Vec<Vec<u8>> {
        let step = (bytes.len() / 40).max(1);
        let mut out: Vec<Vec<u8>> = (0..bytes.len())
            .step_by(step)
            .map(|n| bytes[..n].to_vec())
            .collect();
        for i in (0..bytes.len()).step_by(step) {
            for v in [b'"', b'<', b'9', b'-', b'\n', 0xff] {
                let mut b = bytes.to_vec();
                b[i] = v;
                out.push(b);
            }
        }
        let mut numbers = Vec::new();
        let mut i = 0;
        while i < bytes.len() && numbers.len() < 25 {
            if bytes[i].is_ascii_digit() {
                let j = i + bytes[i..]
                    .iter()
                    .take_while(|c| c.is_ascii_digit() || **c == b'.')
                    .count();
                numbers.push((i, j));
                i = j;
            } else {
                i += 1;
            }
        }
        for (a, b) in numbers {
            for v in [
                "18446744073709551616",
                "4294967296",
                "-1",
                "1e309",
                "nan",
                "-0",
                "99999999999",
            ] {
                let mut x = bytes[..a].to_vec();
                x.extend_from_slice(v.as_bytes());
                x.extend_from_slice(&bytes[b..]);
                out.push(x);
            }
        }
        out
    }

    /// Hostile input (issue 20), the entry point of fuzz/fuzz_targets/label_import.rs on stable:
    /// every format's fixture with its annotation file in hostile variants. Each import is an
    /// answer or an error; never a panic, and no image path outside the import folder.
    #[test]
    fn importers_survive_truncations_and_edits() {
        let root = fixture_paths::fixtures().join(DATUMARO);
        let cases = [
            (
                Format::Coco,
                "coco_dataset/coco_instances",
                "annotations/instances_train.json",
            ),
            (Format::Voc, "voc_dataset/voc_dataset2", "Annotations/b.xml"),
            (
                Format::Cvat,
                "cvat_dataset/for_images/export_project",
                "annotations.xml",
            ),
            (Format::Cvat, "cvat_dataset/for_video", "annotations.xml"),
            (Format::Yolo, "yolo_dataset/strict", "obj_train_data/1.txt"),
            (Format::Yolo, "yolo_dataset/strict", "obj.names"),
        ];
        let (mut ok, mut err) = (0, 0);
        for (format, set, file) in cases {
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path().join("set");
            copy_dir(&root.join(set), &dir);
            let bytes = std::fs::read(dir.join(file)).unwrap();
            for v in hostile_variants(&bytes) {
                std::fs::write(dir.join(file), &v).unwrap();
                match read(format, &dir) {
                    Ok(imp) => {
                        ok += 1;
                        for im in &imp.dataset.images {
                            if let Some(p) = &im.path {
                                assert!(p.starts_with(&dir), "{set}: {} outside", p.display());
                            }
                        }
                    }
                    Err(e) => {
                        err += 1;
                        assert!(!e.to_string().is_empty());
                    }
                }
            }
        }
        assert!(ok > 0 && err > 0, "{ok} imported, {err} refused");
    }

    #[test]
    fn datumaro_fixtures_import() {
        datumaro_import(&fixture_paths::fixtures().join(DATUMARO));
        if let Some(ext) = fixture_paths::external("datumaro annotations") {
            datumaro_import(&ext.join(DATUMARO));
        }
    }

    fn datumaro_import(root: &Path) {
        assert!(
            root.is_dir(),
            "{}: the datumaro fixtures are missing",
            root.display()
        );
        let coco = read(Format::Coco, &root.join("coco_dataset/coco_instances"))
            .unwrap()
            .dataset;
        assert_eq!(coco.images.len(), 2);
        let a = coco.images.iter().find(|i| i.file == "a.jpg").unwrap();
        assert_eq!(
            a.boxes[0],
            DsBox {
                id: 1,
                x: 2.0,
                y: 2.0,
                w: 3.0,
                h: 1.0,
                label: "b".into(),
                ..Default::default()
            }
        );
        assert!(a.path.is_some());
        let coco2 = read(Format::Coco, &root.join("coco_dataset/coco"))
            .unwrap()
            .dataset;
        assert!(coco2.images.iter().map(|i| i.boxes.len()).sum::<usize>() >= 2);

        for sub in ["strict", "annotations", "labels"] {
            let y = read(Format::Yolo, &root.join("yolo_dataset").join(sub))
                .unwrap()
                .dataset;
            assert!(!y.images.is_empty(), "{sub}");
            let b = &y.images[0].boxes;
            assert_eq!(b.len(), 2, "{sub}");
            assert_eq!(b[0].label, "label_2");
            let (w, h) = (y.images[0].width as f64, y.images[0].height as f64);
            assert!(
                (b[0].x - (0.133333 - 0.266667 / 2.0) * w).abs() < 1e-6 && (b[0].h - 0.2 * h).abs() < 1e-6
            );
        }

        let v1 = read(Format::Voc, &root.join("voc_dataset/voc_dataset1"))
            .unwrap()
            .dataset;
        let im = &v1.images[0];
        assert_eq!((im.width, im.height), (20, 10));
        assert_eq!(
            im.boxes[0],
            DsBox {
                id: 1,
                x: 0.0,
                y: 1.0,
                w: 3.0,
                h: 3.0,
                label: "cat".into(),
                truncated: true,
                ..Default::default()
            }
        );
        assert_eq!(im.boxes.len(), 2, "parts are not boxes of their own");
        let v2 = read(Format::Voc, &root.join("voc_dataset/voc_dataset2"))
            .unwrap()
            .dataset;
        assert_eq!(v2.images.len(), 5);
        assert_eq!(v2.labels[0], "background");
        read(Format::Voc, &root.join("voc_dataset/voc_dataset3")).unwrap();

        let t = read(Format::Cvat, &root.join("cvat_dataset/for_images/export_task"))
            .unwrap()
            .dataset;
        assert_eq!(t.images.len(), 2);
        assert_eq!(
            t.images[0].boxes[0],
            DsBox {
                id: 1,
                x: 0.0,
                y: 2.0,
                w: 4.0,
                h: 2.0,
                label: "label1".into(),
                occluded: true,
                ..Default::default()
            }
        );
        assert!(t.images[0].path.is_some());
        let p = read(Format::Cvat, &root.join("cvat_dataset/for_images/export_project"))
            .unwrap()
            .dataset;
        assert_eq!(p.images.len(), 6);
        assert!(
            p.images.iter().all(|i| i.path.is_some()),
            "subset folders resolve"
        );
        let v = read(Format::Cvat, &root.join("cvat_dataset/for_video"))
            .unwrap()
            .dataset;
        assert_eq!(v.images.len(), 1, "only frame 10 has a box inside");
        assert_eq!(v.images[0].boxes[0].w, 7.0);
        assert_eq!((v.images[0].width, v.images[0].height), (25, 20));
        assert!(v.images[0].path.is_some());
    }

    #[test]
    fn bad_input_names_file_and_position() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("annotations.json"), r#"{"images":[{"id":1,"file_name":"a.png"}],"categories":[{"id":1,"name":"car"}],"annotations":[{"id":7,"image_id":1,"category_id":1,"bbox":[1,2,3]}]}"#).unwrap();
        let e = read(Format::Coco, dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("annotations.json") && e.contains("annotation id 7") && e.contains("4 numbers"),
            "{e}"
        );
        let d = dir.path().join("voc");
        std::fs::create_dir_all(d.join("Annotations")).unwrap();
        std::fs::write(d.join("Annotations/x.xml"), "<annotation>\n<object><name>car</name><bndbox><xmin>1</xmin><ymin>a</ymin><xmax>3</xmax><ymax>4</ymax></bndbox></object></annotation>").unwrap();
        let e = read(Format::Voc, &d).unwrap_err().to_string();
        assert!(
            e.contains("x.xml") && e.contains("<object> 1") && e.contains("line 2") && e.contains("<ymin>"),
            "{e}"
        );
        std::fs::write(d.join("Annotations/x.xml"), "<annotation><object>").unwrap();
        let e = read(Format::Voc, &d).unwrap_err().to_string();
        assert!(e.contains("x.xml: line 1"), "{e}");
        let y = dir.path().join("yolo");
        std::fs::create_dir_all(&y).unwrap();
        std::fs::write(y.join("obj.names"), "car\n").unwrap();
        let mut png = Vec::new();
        image::RgbImage::new(8, 8)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        std::fs::write(y.join("1.png"), &png).unwrap();
        std::fs::write(y.join("1.txt"), "0 0.5 0.5 0.1 0.1\n3 0.5 0.5 0.1 0.1\n").unwrap();
        let e = read(Format::Yolo, &y).unwrap_err().to_string();
        assert!(
            e.contains("1.txt: line 2") && e.contains("class 3 is not in obj.names"),
            "{e}"
        );
    }
}
