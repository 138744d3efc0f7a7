use anyhow::Context;
use clap::Args as ClapArgs;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use vpd_log::ingest::{self, ImageFolder, IngestReport, IngestSources};

/// Convert camera and radar logs into a vpd MCAP log.
///
/// Either an image folder (with optional radar CSV and calibration JSON) or a ROS 2 bag in MCAP
/// or sqlite3 (.db3) storage. Bad items (unreadable images, timestamps going backwards or repeated, NaN or negative
/// radar ranges, unparsable rows) are skipped and listed at the end; --strict fails on the first.
/// The output appears only when the ingest succeeds.
#[derive(ClapArgs)]
#[command(
    after_help = "Examples:\n  vpd ingest --images frames/ --fps 20 --calib calib.json --radar radar.csv -o log.mcap\n  vpd ingest --ros2 my_bag/ -o log.mcap --topic-map /cam/image_raw=/camera/front"
)]
pub struct Args {
    /// Folder of PNG or JPEG frames. Timestamps from DIR/index.csv (columns file,timestamp_ns) or
    /// from numeric file names with --fps.
    #[arg(long, value_name = "DIR", conflicts_with = "ros2")]
    pub images: Option<PathBuf>,
    /// Index CSV (file,timestamp_ns) when it is not DIR/index.csv.
    #[arg(long, value_name = "CSV", requires = "images")]
    pub index: Option<PathBuf>,
    /// Frame rate for numerically named frames (frame N at N/fps s).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Time of frame 0 for numerically named frames, ns since the epoch.
    #[arg(long, default_value_t = 0)]
    pub start_ns: u64,
    /// Radar CSV: timestamp_ns,target_id,range_m,range_rate_mps,azimuth_rad,strength.
    #[arg(long, value_name = "CSV", conflicts_with = "ros2")]
    pub radar: Option<PathBuf>,
    /// Calibration JSON: width, height, fx, fy, cx, cy (or K), camera_height_m, pitch_rad.
    #[arg(long, value_name = "JSON", conflicts_with = "ros2")]
    pub calib: Option<PathBuf>,
    /// A ROS 2 bag in MCAP or sqlite3 storage: the .mcap or .db3 file, or its folder (split files
    /// read in order). A .db3 from before Iron stores no message definitions: vpd's own of the
    /// four types it ingests are used.
    #[arg(long, value_name = "BAG")]
    pub ros2: Option<PathBuf>,
    /// Output topic for a bag topic, SRC=DST (repeatable).
    #[arg(long, value_name = "SRC=DST", requires = "ros2")]
    pub topic_map: Vec<String>,
    /// Fail on the first bad item instead of skipping it.
    #[arg(long)]
    pub strict: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
    /// Output MCAP file (never one of the inputs).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let inputs: Vec<&std::path::Path> = [&a.images, &a.index, &a.radar, &a.calib, &a.ros2]
        .into_iter()
        .flatten()
        .map(PathBuf::as_path)
        .collect();
    crate::outputs::file(&a.output, &inputs, a.force)?;
    let pb = crate::progress::bar(0, "ingest");
    let progress = |done: u64, total: u64| {
        pb.set_length(total);
        pb.set_position(done);
    };
    let report = if let Some(bag) = &a.ros2 {
        let mut map = BTreeMap::new();
        for m in &a.topic_map {
            let (s, d) = m
                .split_once('=')
                .with_context(|| format!("--topic-map {m}: expected SRC=DST"))?;
            map.insert(s.to_string(), d.to_string());
        }
        ingest::ingest_ros2(bag, &a.output, &map, a.strict, &progress)?
    } else {
        if a.images.is_none() && a.radar.is_none() {
            anyhow::bail!("nothing to ingest: give --images DIR and/or --radar CSV, or --ros2 BAG");
        }
        let src = IngestSources {
            images: a.images.as_ref().map(|d| ImageFolder {
                dir: d.clone(),
                index: a.index.clone(),
                fps: a.fps,
                start_ns: a.start_ns,
                frame_id: String::new(),
            }),
            radar: a.radar.clone(),
            calib: a.calib.clone(),
            strict: a.strict,
        };
        ingest::ingest_files(&src, &a.output, &progress)?
    };
    pb.finish_and_clear();
    if report.messages.values().all(|&n| n == 0) {
        tracing::warn!(
            "nothing was ingested: no camera, calibration or radar data found (see the skipped items)"
        );
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report);
    }
    Ok(ExitCode::SUCCESS)
}

fn print_report(r: &IngestReport) {
    println!(
        "wrote {} ({} bytes) in {:.2} s",
        r.output.display(),
        r.output_bytes,
        r.seconds
    );
    if r.seconds > 0.0 && r.input_bytes > 0 {
        println!(
            "input {:.1} MB at {:.1} MB/s",
            r.input_bytes as f64 / 1e6,
            r.input_bytes as f64 / 1e6 / r.seconds
        );
    }
    for (src, dst) in &r.topic_map {
        println!("  {src} -> {dst}");
    }
    for (t, n) in &r.messages {
        println!("  {t:32} {n:>7} messages");
    }
    if r.skipped_total == 0 {
        println!("skipped: none");
    } else {
        println!("skipped:");
        for (reason, n) in &r.skipped_by_reason {
            println!("  {reason}: {n}");
        }
        for s in r.skipped.iter().take(20) {
            println!("    {} {}: {}", s.source.display(), s.position, s.detail);
        }
        let shown = r.skipped.len().min(20) as u64;
        if r.skipped_total > shown {
            println!(
                "    ... and {} more (--json lists the first {})",
                r.skipped_total - shown,
                vpd_log::ingest::MAX_LISTED_SKIPS
            );
        }
    }
}
