//! Annotation formats: COCO JSON, YOLO txt (darknet layout), Pascal VOC XML and CVAT XML.
//!
//! Each reads and writes a [`Dataset`], whose boxes are in the store's convention (pixels, x, y,
//! w, h from the top-left corner); the conversion to and from each format's own convention lives
//! in that format's two functions:
//! - COCO: `bbox` [x, y, w, h], pixels from the top-left (the store's convention).
//! - YOLO: `class cx cy w h`, centre and size divided by the image's width and height.
//! - VOC: `xmin ymin xmax ymax`, 1-based inclusive pixel corners: xmin = x + 1, xmax = x + w.
//! - CVAT: `xtl ytl xbr ybr`, 0-based continuous corners: xbr = x + w.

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
            "yolo" => Some(Format::Yolo),
            "voc" | "pascal-voc" => Some(Format::Voc),
            "cvat" => Some(Format::Cvat),
            _ => None,
        }
    }
    /// The folder, inside an export, that holds the images.
    pub fn image_folder(self) -> &'static str {
        match self {
            Format::Coco | Format::Cvat => "images",
            Format::Yolo => "obj_train_data",
            Format::Voc => "JPEGImages",
        }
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
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct DsImage {
    /// Numeric id where the format has one (COCO image id); else 0.
    pub id: i64,
    /// File name relative to the format's image folder (may include a subset folder).
    pub file: String,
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

#[derive(Debug, Clone, PartialEq)]
pub struct DsBox {
    pub id: i64,
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
    pub label: String,
    pub score: Option<f64>,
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
/// export in a temporary folder and renames it). `predictions`: COCO only, a results file.
pub fn write(format: Format, ds: &Dataset, dir: &Path, predictions: Option<&Dataset>) -> Result<()> {
    match format {
        Format::Coco => coco_write(ds, dir, predictions),
        Format::Yolo => yolo_write(ds, dir),
        Format::Voc => voc_write(ds, dir),
        Format::Cvat => cvat_write(ds, dir),
    }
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

fn write_images(ds: &Dataset, dir: &Path, folder: &str) -> Result<()> {
    for im in &ds.images {
        if let Some(d) = &im.data {
            write_file(&dir.join(folder).join(&im.file), d)?;
        }
    }
    Ok(())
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
    let cat = |l: &str| label_index(&ds.labels)[l] as i64 + 1;
    let categories: Vec<Value> = ds
        .labels
        .iter()
        .enumerate()
        .map(|(i, n)| json!({"id": i + 1, "name": n, "supercategory": ""}))
        .collect();
    let mut images = Vec::new();
    let mut anns = Vec::new();
    for im in &ds.images {
        let mut j = json!({"id": im.id, "file_name": im.file, "width": im.width, "height": im.height});
        for (k, v) in &im.extra {
            j[k] = v.clone();
        }
        images.push(j);
        for b in &im.boxes {
            let mut a = json!({
                "id": b.id, "image_id": im.id, "category_id": cat(&b.label),
                "bbox": [b.x, b.y, b.w, b.h], "area": b.w * b.h, "iscrowd": 0, "segmentation": [],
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
        &dir.join("annotations.json"),
        serde_json::to_string_pretty(&doc).expect("json").as_bytes(),
    )?;
    if let Some(p) = predictions {
        let res: Vec<Value> = p
            .images
            .iter()
            .flat_map(|im| {
                im.boxes.iter().map(move |b| {
                    json!({"image_id": im.id, "category_id": label_index(&ds.labels).get(b.label.as_str()).map(|i| *i as i64 + 1).unwrap_or(0),
                           "bbox": [b.x, b.y, b.w, b.h], "score": b.score.unwrap_or(1.0)})
                })
            })
            .collect();
        write_file(
            &dir.join("predictions.json"),
            serde_json::to_string_pretty(&res).expect("json").as_bytes(),
        )?;
    }
    write_images(ds, dir, Format::Coco.image_folder())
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
        files.push((path.to_path_buf(), String::new()));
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
            ds.images[ii].boxes.push(DsBox {
                id,
                x: v[0],
                y: v[1],
                w: v[2],
                h: v[3],
                label,
                score,
            });
        }
    }
    Ok(Imported { dataset: ds, origins })
}

// ---------------------------------------------------------------- YOLO

fn yolo_write(ds: &Dataset, dir: &Path) -> Result<()> {
    let idx = label_index(&ds.labels);
    let mut names = String::new();
    for l in &ds.labels {
        names.push_str(l);
        names.push('\n');
    }
    write_file(&dir.join("obj.names"), names.as_bytes())?;
    let data = format!(
        "classes = {}\ntrain = data/train.txt\nnames = data/obj.names\nbackup = backup/\n",
        ds.labels.len()
    );
    write_file(&dir.join("obj.data"), data.as_bytes())?;
    let mut list = String::new();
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
            let _ = writeln!(
                txt,
                "{} {:.6} {:.6} {:.6} {:.6}",
                idx[b.label.as_str()],
                (b.x + b.w / 2.0) / iw,
                (b.y + b.h / 2.0) / ih,
                b.w / iw,
                b.h / ih
            );
        }
        let stem = Path::new(&im.file).with_extension("txt");
        write_file(&dir.join("obj_train_data").join(stem), txt.as_bytes())?;
        let _ = writeln!(list, "data/obj_train_data/{}", im.file);
    }
    write_file(&dir.join("train.txt"), list.as_bytes())?;
    write_images(ds, dir, Format::Yolo.image_folder())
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

fn yolo_read(path: &Path) -> Result<Imported> {
    let root = if path.is_file() {
        path.parent().unwrap_or(Path::new(".")).to_path_buf()
    } else {
        path.to_path_buf()
    };
    let names_path = root.join("obj.names");
    let labels: Vec<String> = if names_path.is_file() {
        read_text(&names_path)?
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(String::from)
            .collect()
    } else {
        return Err(Error::NotFound(format!(
            "{}: no obj.names (the class names, one a line)",
            root.display()
        )));
    };
    let mut files = Vec::new();
    walk(&root, &mut files)?;
    let lists = ["obj.names", "train.txt", "valid.txt", "val.txt", "test.txt"];
    let mut ds = Dataset {
        labels: labels.clone(),
        images: Vec::new(),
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
        let mut im = DsImage {
            file: image
                .strip_prefix(&root)
                .unwrap_or(&image)
                .to_string_lossy()
                .into_owned(),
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
                    format!("class {c} is not in obj.names ({} names)", labels.len()),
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
                score: None,
            });
        }
        ds.images.push(im);
        origins.push(f);
    }
    Ok(Imported { dataset: ds, origins })
}

// ---------------------------------------------------------------- VOC

fn voc_write(ds: &Dataset, dir: &Path) -> Result<()> {
    let mut list = String::new();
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
            let _ = writeln!(x, "  <object>\n    <name>{}</name>\n    <pose>Unspecified</pose>\n    <truncated>0</truncated>\n    <difficult>0</difficult>", esc(&b.label));
            let _ = writeln!(
                x,
                "    <bndbox>\n      <xmin>{}</xmin>\n      <ymin>{}</ymin>\n      <xmax>{}</xmax>\n      <ymax>{}</ymax>\n    </bndbox>\n  </object>",
                num(b.x + 1.0),
                num(b.y + 1.0),
                num(b.x + b.w),
                num(b.y + b.h)
            );
        }
        x.push_str("</annotation>\n");
        let stem = Path::new(&im.file).with_extension("");
        write_file(
            &dir.join("Annotations").join(stem.with_extension("xml")),
            x.as_bytes(),
        )?;
        let _ = writeln!(list, "{}", stem.display());
    }
    write_file(&dir.join("ImageSets/Main/default.txt"), list.as_bytes())?;
    let mut lm = String::from("# label:color_rgb:parts:actions\n");
    for l in &ds.labels {
        let _ = writeln!(lm, "{l}:::");
    }
    write_file(&dir.join("labelmap.txt"), lm.as_bytes())?;
    write_images(ds, dir, Format::Voc.image_folder())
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
        let size = child(ann, "size");
        let dim = |k: &str| {
            size.and_then(|s| child_text(s, k))
                .and_then(|t| t.parse::<f64>().ok())
                .unwrap_or(0.0) as u32
        };
        let jp = root.join("JPEGImages");
        let mut cands = vec![jp.join(&file)];
        cands.extend(with_image_exts(&jp.join(Path::new(&file).with_extension(""))));
        let mut im = DsImage {
            file: file.clone(),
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
            // 1-based inclusive corners.
            im.boxes.push(DsBox {
                id: k as i64 + 1,
                x: c[0] - 1.0,
                y: c[1] - 1.0,
                w: c[2] - c[0] + 1.0,
                h: c[3] - c[1] + 1.0,
                label: name,
                score: None,
            });
        }
        ds.images.push(im);
        origins.push(f);
    }
    Ok(Imported { dataset: ds, origins })
}

// ---------------------------------------------------------------- CVAT

fn cvat_write(ds: &Dataset, dir: &Path) -> Result<()> {
    let mut x = String::from("<?xml version=\"1.0\" encoding=\"utf-8\"?>\n<annotations>\n  <version>1.1</version>\n  <meta>\n    <task>\n");
    let _ = writeln!(
        x,
        "      <size>{}</size>\n      <mode>annotation</mode>\n      <labels>",
        ds.images.len()
    );
    for l in &ds.labels {
        let _ = writeln!(x, "        <label>\n          <name>{}</name>\n          <attributes>\n          </attributes>\n        </label>", esc(l));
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
                "    <box label=\"{}\" occluded=\"0\" source=\"manual\" xtl=\"{}\" ytl=\"{}\" xbr=\"{}\" ybr=\"{}\" z_order=\"0\">\n    </box>",
                esc(&b.label),
                num(b.x),
                num(b.y),
                num(b.x + b.w),
                num(b.y + b.h)
            );
        }
        x.push_str("  </image>\n");
    }
    x.push_str("</annotations>\n");
    write_file(&dir.join("annotations.xml"), x.as_bytes())?;
    write_images(ds, dir, Format::Cvat.image_folder())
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
            Ok(DsBox {
                id,
                x: xtl,
                y: ytl,
                w: xbr - xtl,
                h: ybr - ytl,
                label,
                score: None,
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
                            score: None,
                        },
                        DsBox {
                            id: 2,
                            x: 33.3,
                            y: 12.7,
                            w: 30.7,
                            h: 35.3,
                            label: "truck & bus".into(),
                            score: None,
                        },
                    ],
                    ..Default::default()
                },
                DsImage {
                    id: 4,
                    file: "b.png".into(),
                    data: Some(png),
                    width: 64,
                    height: 48,
                    ..Default::default()
                },
            ],
        }
    }

    #[test]
    fn round_trip_each_format_within_half_a_pixel() {
        for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
            let dir = tempfile::tempdir().unwrap();
            let ds = sample();
            write(f, &ds, dir.path(), None).unwrap();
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
                for (x, y) in im.boxes.iter().zip(&b.boxes) {
                    assert_eq!(x.label, y.label);
                    for (p, q) in [(x.x, y.x), (x.y, y.y), (x.w, y.w), (x.h, y.h)] {
                        assert!((p - q).abs() <= 0.5, "{f:?}: {x:?} vs {y:?}");
                        if f != Format::Yolo {
                            assert!((p - q).abs() < 1e-9, "{f:?} is exact: {x:?} vs {y:?}");
                        }
                    }
                }
            }
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig { cases: 24, ..Default::default() })]
        /// Any box inside any image size survives every format within half a pixel.
        #[test]
        fn any_box_round_trips(iw in 8u32..4000, ih in 8u32..3000, fx in 0.0f64..0.9, fy in 0.0f64..0.9, fw in 0.01f64..0.1, fh in 0.01f64..0.1) {
            let (x, y) = (fx * iw as f64, fy * ih as f64);
            let (w, h) = ((fw * iw as f64).max(0.5), (fh * ih as f64).max(0.5));
            let ds = Dataset {
                labels: vec!["car".into()],
                images: vec![DsImage { id: 1, file: "a.png".into(), width: iw, height: ih,
                    boxes: vec![DsBox { id: 1, x, y, w, h, label: "car".into(), score: None }], ..Default::default() }],
            };
            for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
                let dir = tempfile::tempdir().unwrap();
                let mut png = Vec::new();
                image::RgbImage::new(iw, ih).write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
                let mut d2 = ds.clone();
                d2.images[0].data = Some(png);
                write(f, &d2, dir.path(), None).unwrap();
                let back = read(f, dir.path()).unwrap().dataset;
                let b = &back.images[0].boxes[0];
                for (p, q) in [(x, b.x), (y, b.y), (w, b.w), (h, b.h)] {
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
            score: None,
        };
        for f in [Format::Coco, Format::Yolo, Format::Voc, Format::Cvat] {
            write(f, &ds, &dir.path().join(f.name()), None).unwrap();
        }
        let coco: Value =
            serde_json::from_str(&read_text(&dir.path().join("coco/annotations.json")).unwrap()).unwrap();
        assert_eq!(coco["annotations"][0]["bbox"], json!([4.0, 8.0, 16.0, 24.0]));
        let yolo = read_text(&dir.path().join("yolo/obj_train_data/a.txt")).unwrap();
        assert_eq!(yolo.trim(), "0 0.187500 0.416667 0.250000 0.500000");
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
                score: None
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
                score: None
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
                score: None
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
