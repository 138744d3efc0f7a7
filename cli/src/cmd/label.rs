use anyhow::{bail, Context};
use clap::{Args as ClapArgs, Subcommand, ValueEnum};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use vpd_label::{anchors, eval, writeback, BoxSet, Format, ImportFrom, Source, Store};

/// An annotation format, in the layout its tools read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum FormatArg {
    /// annotations/instances_{train,val}.json beside images/{train,val}/ (Datumaro, pycocotools).
    Coco,
    /// Ultralytics: data.yaml (path, train, val, names), images/{train,val}/, labels/{train,val}/.
    /// Darknet layouts (obj.names) are read too.
    Yolo,
    /// Pascal VOC: Annotations/, ImageSets/Main/{train,val}.txt, JPEGImages/ (each image in its
    /// own format), integer pixel corners.
    Voc,
    /// CVAT 1.1 for images: one task, annotations.xml and images/; each box's source.
    Cvat,
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Format {
        match f {
            FormatArg::Coco => Format::Coco,
            FormatArg::Yolo => Format::Yolo,
            FormatArg::Voc => Format::Voc,
            FormatArg::Cvat => Format::Cvat,
        }
    }
}

/// What a train/val split keeps together.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SplitByArg {
    /// Frames go either way (neighbouring frames of a log then sit in both subsets).
    Frame,
    /// All frames of a log go to one subset (no near-duplicate frames across the split).
    Log,
}

/// Who made imported boxes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ImportSourceArg {
    /// Labels (reviewed), each box of the source its file records (COCO attributes, CVAT
    /// source: manual, auto, file), a person's where the format has none.
    Recorded,
    /// A person's labels, reviewed.
    Person,
    /// The model's boxes, to review.
    Model,
    /// Ground truth, to review.
    GroundTruth,
}

/// Label bounding boxes: fill a store from logs, review in the browser, export and import COCO,
/// YOLO, VOC and CVAT, write labels back into logs, choose anchors, evaluate the model.
#[derive(ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: Cmd,
}

#[derive(Subcommand)]
pub enum Cmd {
    /// Fill the store (created when missing) with a log's frames and the boxes of one topic.
    ///
    /// The topics are chosen by meaning: --camera (also --topic) names the topic of the frames,
    /// --from the topic of the boxes; --start/--end import only the frames (and their boxes) in
    /// that log-time range.
    Import {
        /// The MCAP log.
        log: PathBuf,
        /// The label store (SQLite file).
        #[arg(long)]
        store: PathBuf,
        /// ground-truth (/ground_truth/boxes), perception (/perception/boxes, the model's) or
        /// labels (/labels/boxes, a person's, already reviewed).
        #[arg(long, value_name = "ground-truth|perception|labels")]
        from: String,
        /// Camera topic whose frames are imported (the boxes' frames).
        #[arg(long, visible_alias = "topic", default_value = vpd_msgs::topics::CAMERA_FRONT)]
        camera: String,
        #[command(flatten)]
        range: crate::cmd::select::RangeArgs,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Serve the review page on http://127.0.0.1:PORT/ until interrupted.
    Serve {
        /// The label store.
        store: PathBuf,
        /// Port (0 picks a free one; the address is printed on the first line).
        #[arg(long, default_value_t = 8765)]
        port: u16,
        /// Address to bind; anything but loopback exposes the store to the network.
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
    },
    /// Write boxes and their images in an annotation format to a folder, split into train and val.
    Export {
        /// The label store.
        store: PathBuf,
        #[arg(long, value_enum)]
        format: FormatArg,
        /// Output folder, created (built beside it and renamed into place; it may not hold the
        /// store or a log of its frames).
        #[arg(long)]
        out: PathBuf,
        /// Which boxes: reviewed (the labels), active, ground-truth, model or person.
        #[arg(long, default_value = "reviewed")]
        boxes: String,
        /// COCO only: also write predictions_{train,val}.json, results files of this set (e.g.
        /// model).
        #[arg(long)]
        predictions: Option<String>,
        /// Share of the images in val (0 puts all in train). CVAT writes one task, unsplit.
        #[arg(long, default_value_t = 0.2)]
        val_fraction: f64,
        /// What the split keeps together.
        #[arg(long, value_enum, default_value = "frame")]
        split_by: SplitByArg,
        /// Seed of the split: the same seed and store give the same split, and a frame keeps its
        /// subset as frames are added.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Replace OUT if it exists and is not empty.
        #[arg(long)]
        force: bool,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Read annotations in a format into the store; images matching a stored frame (sha256) are
    /// that frame.
    ImportAnnotations {
        /// The annotations: a folder in the format's layout, or its annotation file.
        dir: PathBuf,
        #[arg(long, value_enum)]
        format: FormatArg,
        /// The label store (created when missing).
        #[arg(long)]
        store: PathBuf,
        /// Who made the boxes.
        #[arg(long, value_enum, default_value = "recorded")]
        source: ImportSourceArg,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Copy a log with its reviewed boxes as /labels/boxes and /labels/overlay.
    Writeback {
        /// The label store.
        store: PathBuf,
        /// The log the frames came from.
        log: PathBuf,
        /// The new log (never the input log or the store).
        #[arg(short, long)]
        output: PathBuf,
        /// Camera topic the boxes belong to.
        #[arg(long, default_value = vpd_msgs::topics::CAMERA_FRONT)]
        camera: String,
        /// Overwrite an existing output.
        #[arg(long)]
        force: bool,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Anchor boxes by k-means with 1 - IoU distance on box sizes.
    Anchors {
        /// The label store.
        store: PathBuf,
        /// Number of anchors (the paper's M = 3).
        #[arg(long, default_value_t = 3)]
        k: usize,
        /// Which boxes: reviewed, active, ground-truth, model or person.
        #[arg(long, default_value = "reviewed")]
        boxes: String,
        /// k-means runs from different seeds; the best mean IoU is kept.
        #[arg(long, default_value_t = 10)]
        restarts: usize,
        /// Seed of the k-means starts (the same seed and boxes give the same anchors).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Recall and AP at IoU 0.5 (pycocotools' 101-point interpolation) of one box set against
    /// another.
    Eval {
        /// The label store.
        store: PathBuf,
        /// The predictions: model (everything the model gave, also boxes a person later
        /// deleted or corrected), or any box set.
        #[arg(long, default_value = "model")]
        pred: String,
        /// ground-truth (the synthetic world's boxes) or person (the reviewed labels).
        #[arg(long, default_value = "person")]
        truth: String,
        /// IoU a prediction needs to match a truth box.
        #[arg(long, default_value_t = 0.5)]
        iou: f64,
        /// Print JSON (keys recall, ap50, classes...).
        #[arg(long)]
        json: bool,
    },
    /// Write a small demo log: frames with ground-truth and model boxes (for trying vpd label).
    Demo {
        /// The log to write.
        output: PathBuf,
        /// Frames to write.
        #[arg(long, default_value_t = 8)]
        frames: u32,
        /// Seed of the scenes and the model's boxes.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// JPEG frames instead of PNG.
        #[arg(long)]
        jpeg: bool,
        /// Frame width, pixels (e.g. 1920 for a real camera's size).
        #[arg(long, default_value_t = 228)]
        width: u32,
        /// Frame height, pixels.
        #[arg(long, default_value_t = 228)]
        height: u32,
        /// Overwrite an existing output.
        #[arg(long)]
        force: bool,
    },
}

fn box_set(flag: &str, s: &str) -> anyhow::Result<BoxSet> {
    BoxSet::parse(s)
        .with_context(|| format!("{flag} {s:?}: expected reviewed, active, ground-truth, model or person"))
}

/// Opens the store for an import (creating it), runs `f`, and removes a store this import created
/// when the import fails: a failed first import leaves no empty store behind.
fn importing<T>(
    store: &std::path::Path,
    f: impl FnOnce(&mut Store) -> vpd_label::Result<T>,
) -> anyhow::Result<T> {
    let existed = store.exists();
    // The store is closed (the closure's end) before it is removed.
    let r = Store::open(store, true).and_then(|mut s| f(&mut s));
    if r.is_err() && !existed {
        for suffix in ["", "-wal", "-shm", "-journal"] {
            let mut p = store.as_os_str().to_owned();
            p.push(suffix);
            let _ = std::fs::remove_file(p);
        }
    }
    Ok(r?)
}

fn print_json(v: &impl serde::Serialize) -> anyhow::Result<()> {
    println!("{}", serde_json::to_string_pretty(v)?);
    Ok(())
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    match a.command {
        Cmd::Import {
            log,
            store,
            from,
            camera,
            range,
            json,
        } => {
            let f = ImportFrom::parse(&from)
                .with_context(|| format!("--from {from:?}: expected ground-truth, perception or labels"))?;
            crate::outputs::not_an_input(&store, &[&log])?;
            let (start, end) = range.resolve(&log)?;
            let r = importing(&store, |s| {
                vpd_label::import_log_between(s, &log, f, &camera, start, end)
            })?;
            if !r.topic_present {
                eprintln!(
                    "warning: {} has no {} topic: frames imported, no boxes",
                    log.display(),
                    f.topic()
                );
            }
            if json {
                print_json(&r)?;
            } else {
                println!(
                    "{}: {} frames ({} new), {} boxes from {}{}{}",
                    log.display(),
                    r.frames,
                    r.new_images,
                    r.boxes,
                    f.topic(),
                    if r.already_imported > 0 {
                        format!(", {} frames imported before", r.already_imported)
                    } else {
                        String::new()
                    },
                    if r.unmatched_messages > 0 {
                        format!(", {} box messages matched no frame", r.unmatched_messages)
                    } else {
                        String::new()
                    },
                );
            }
        }
        Cmd::Serve { store, port, host } => {
            let addr = format!("{host}:{port}");
            let server = vpd_label::serve::Server::bind(&store, &addr)?;
            let ip = server.addr().ip();
            if !ip.is_loopback() {
                eprintln!(
                    "warning: serving on {ip}, reachable from other machines; the page has no authentication"
                );
            }
            println!("serving {} on http://{}/", store.display(), server.addr());
            std::io::stdout().flush()?;
            server.run()?;
        }
        Cmd::Export {
            store,
            format: f,
            out,
            boxes,
            predictions,
            val_fraction,
            split_by,
            seed,
            force,
            json,
        } => {
            if !(0.0..=1.0).contains(&val_fraction) {
                return Err(crate::outputs::usage(format!(
                    "--val-fraction {val_fraction}: expected a number in [0, 1]"
                )));
            }
            let s = Store::open(&store, false)?;
            let logs: std::collections::BTreeSet<PathBuf> =
                s.images()?.into_iter().map(|i| PathBuf::from(i.log)).collect();
            let inputs: Vec<&std::path::Path> = std::iter::once(store.as_path())
                .chain(logs.iter().map(PathBuf::as_path))
                .collect();
            crate::outputs::folder(&out, &inputs, force, crate::outputs::Folder::ReplacedUnlessEmpty)?;
            let set = box_set("--boxes", &boxes)?;
            let pred = predictions
                .as_deref()
                .map(|p| box_set("--predictions", p))
                .transpose()?;
            let opt = vpd_label::ExportOptions {
                boxes: set,
                predictions: pred,
                split: vpd_label::Split {
                    val_fraction,
                    by: match split_by {
                        SplitByArg::Frame => vpd_label::SplitBy::Frame,
                        SplitByArg::Log => vpd_label::SplitBy::Log,
                    },
                    seed,
                },
                force,
            };
            let r = vpd_label::export(&s, f.into(), &out, &opt)?;
            if r.images == 0 {
                eprintln!("warning: no images for --boxes {boxes} (nothing reviewed yet?)");
            } else if r.val == 0 && val_fraction > 0.0 && f != FormatArg::Cvat {
                eprintln!(
                    "warning: val is empty ({} images{})",
                    r.images,
                    if split_by == SplitByArg::Log {
                        ", too few logs to split by log"
                    } else {
                        ""
                    }
                );
            }
            if json {
                print_json(&r)?;
            } else {
                println!(
                    "{}: {} images ({} train, {} val), {} boxes{}",
                    r.dir.display(),
                    r.images,
                    r.train,
                    r.val,
                    r.boxes,
                    r.predictions
                        .map(|n| format!(", {n} predictions"))
                        .unwrap_or_default()
                );
            }
        }
        Cmd::ImportAnnotations {
            dir,
            format: f,
            store,
            source,
            json,
        } => {
            let src = match source {
                ImportSourceArg::Recorded => None,
                ImportSourceArg::Person => Some(Source::Person),
                ImportSourceArg::Model => Some(Source::Model),
                ImportSourceArg::GroundTruth => Some(Source::GroundTruth),
            };
            crate::outputs::not_an_input(&store, &[&dir])?;
            let r = importing(&store, |s| vpd_label::import_annotations(s, f.into(), &dir, src))?;
            if json {
                print_json(&r)?;
            } else {
                println!(
                    "{}: {} images ({} matched stored frames, {} new, {} without an image file), {} boxes{}",
                    dir.display(),
                    r.images,
                    r.matched_frames,
                    r.new_images,
                    r.missing_image_files,
                    r.boxes,
                    if r.already_imported > 0 {
                        format!(", {} images imported before", r.already_imported)
                    } else {
                        String::new()
                    }
                );
            }
        }
        Cmd::Writeback {
            store,
            log,
            output,
            camera,
            force,
            json,
        } => {
            crate::outputs::file(&output, &[&log, &store], force)?;
            let s = Store::open(&store, false)?;
            let r = writeback::writeback(&s, &log, &output, &camera)?;
            if json {
                let mut v = serde_json::to_value(&r)?;
                v["output"] = serde_json::json!(output);
                print_json(&v)?;
                return Ok(ExitCode::SUCCESS);
            }
            println!(
                "{}: {} messages copied, {} labelled frames, {} boxes",
                output.display(),
                r.copied_messages,
                r.labelled_frames,
                r.boxes
            );
            for t in &r.skipped_topics {
                eprintln!("warning: {t} not copied");
            }
        }
        Cmd::Anchors {
            store,
            k,
            boxes,
            restarts,
            seed,
            json,
        } => {
            let s = Store::open(&store, false)?;
            let set = box_set("--boxes", &boxes)?;
            let sizes: Vec<[f64; 2]> = s.box_set(set)?.iter().map(|b| [b.w, b.h]).collect();
            let Some(a) = anchors::kmeans_iou(&sizes, k, restarts, seed) else {
                bail!(
                    "{}: {} {boxes} boxes, fewer than k = {k}",
                    store.display(),
                    sizes.len()
                );
            };
            if json {
                print_json(&a)?;
            } else {
                println!("{k} anchors from {} {boxes} boxes (w x h, pixels):", a.boxes);
                for (an, n) in a.anchors.iter().zip(&a.counts) {
                    println!("  {:8.2} x {:8.2}   ({n} boxes)", an[0], an[1]);
                }
                println!("mean IoU {:.4}", a.mean_iou);
            }
        }
        Cmd::Eval {
            store,
            pred,
            truth,
            iou,
            json,
        } => {
            let s = Store::open(&store, false)?;
            let p = box_set("--pred", &pred)?;
            let t = match truth.as_str() {
                // A person's truth is what a person reviewed, whoever drew the box first.
                "person" | "reviewed" => BoxSet::Reviewed,
                other => box_set("--truth", other)?,
            };
            if !(0.0..=1.0).contains(&iou) {
                bail!("--iou {iou}: expected a number in [0, 1]");
            }
            let r = eval::evaluate_store(&s, p, t, iou)?;
            if r.classes.is_empty() {
                bail!(
                    "{}: no {truth} boxes on {} images: nothing to evaluate against (review frames first)",
                    store.display(),
                    r.images
                );
            }
            if json {
                print_json(&r)?;
            } else {
                println!(
                    "{} images, {} truth boxes ({truth}), {} predictions ({pred})",
                    r.images, r.truth, r.predictions
                );
                for c in &r.classes {
                    println!(
                        "  {:<16} truth {:>5}  pred {:>5}  recall {:.4}  AP@{iou} {:.4}",
                        c.class, c.truth, c.predictions, c.recall, c.ap50
                    );
                }
                println!("recall {:.4}  ap50 {:.4}", r.recall, r.ap50);
            }
        }
        Cmd::Demo {
            output,
            frames,
            seed,
            jpeg,
            width,
            height,
            force,
        } => {
            if width < 64 || height < 64 || width > 8192 || height > 8192 {
                return Err(crate::outputs::usage(format!(
                    "--width {width} --height {height}: expected 64 to 8192 pixels each"
                )));
            }
            crate::outputs::file(&output, &[], force)?;
            vpd_label::write_demo_log(
                &output,
                &vpd_label::DemoOptions {
                    frames,
                    seed,
                    jpeg,
                    width,
                    height,
                },
            )?;
            println!(
                "{}: {frames} frames with /ground_truth/boxes and /perception/boxes",
                output.display()
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
