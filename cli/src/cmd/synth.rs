use anyhow::Context;
use clap::Args as ClapArgs;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use vpd_sim::synth::{ImageFormat, Scenario, SynthConfig};
use vpd_sim::{Camera, Track};

/// Drive the synthetic world and write a log of every synthetic topic (camera, calibration, /tf,
/// radar, ego state, ground truth state, lane mask and boxes).
///
/// Log times start at --start-time (default 2024-01-01T00:00:00Z, a fixed epoch so that the
/// same command gives the same bytes on any day) and advance with the simulated time.
#[derive(ClapArgs)]
pub struct Args {
    /// track-a, track-b, torcs:PATH (a TORCS track XML) or random:SEED[:MAX_CURVATURE[:arcs]].
    #[arg(long, default_value = "track-a")]
    pub track: String,
    /// Length of a random track, m.
    #[arg(long, default_value_t = 3000.0)]
    pub length: f64,
    /// Maximum curvature of a random track, 1/m.
    #[arg(long, default_value_t = 0.04)]
    pub max_curvature: f64,
    /// Cruise speed, km/h.
    #[arg(long, default_value_t = 76.0)]
    pub speed: f64,
    /// Duration, s.
    #[arg(long, default_value_t = 60.0)]
    pub duration: f64,
    /// Seed of the driver, the lighting and the sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// free (lane keeping) or car-following (the paper's Fig. 14: a lead car at 63-64 km/h).
    #[arg(long, default_value = "free", value_parser = crate::cmd::replay::scenario_names())]
    pub scenario: Scenario,
    /// Start arc length, m (default 0; 1075 on track-b in car following).
    #[arg(long)]
    pub start: Option<f64>,
    /// Peak weaving offset of the driver, m (default 1.5 free, 0 car following).
    #[arg(long)]
    pub weave: Option<f64>,
    /// Scale of the weave's wavelengths (1: 25-300 m; 0.3 weaves about three times as sharply,
    /// with headings to 0.1-0.2 rad).
    #[arg(long, default_value_t = 1.0)]
    pub weave_wavelength: f64,
    /// The weave shrinks by 1 + this x curvature in bends (25: to 44 % in a 20 m bend; 0 keeps the
    /// full weave there, the offsets a closed loop meets when it runs wide in a hairpin).
    #[arg(long, default_value_t = 25.0)]
    pub bend_damping: f64,
    /// Lead car speed, km/h (car following).
    #[arg(long, default_value_t = 63.5)]
    pub lead_speed: f64,
    /// Initial gap to the lead car, m (car following).
    #[arg(long, default_value_t = 60.0)]
    pub lead_gap: f64,
    /// Frame size WxH.
    #[arg(long, default_value = "228x228")]
    pub size: String,
    /// Camera frame rate, Hz.
    #[arg(long, default_value_t = 20.0)]
    pub rate: f64,
    /// Radar scan rate, Hz.
    #[arg(long, default_value_t = 20.0)]
    pub radar_rate: f64,
    /// Camera image format: jpeg or png.
    #[arg(long, default_value = "jpeg")]
    pub format: String,
    /// JPEG quality, 1..100.
    #[arg(long, default_value_t = 90)]
    pub jpeg_quality: u8,
    /// Log time of the first message: an RFC 3339 time (2024-06-30T12:00:00Z,
    /// 2024-06-30T14:00:00.5+02:00) or ns since the Unix epoch (1719748800000000000, or with
    /// "ns").
    #[arg(long, value_name = "TIME", default_value = "2024-01-01T00:00:00Z", value_parser = parse_start_time)]
    pub start_time: u64,
    /// Output MCAP file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print what was written as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// `--start-time`: RFC 3339, or an integer of ns (optionally with "ns").
pub fn parse_start_time(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let digits = t.strip_suffix("ns").unwrap_or(t).trim();
    if !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()) {
        return digits
            .parse::<u64>()
            .map_err(|_| format!("{s:?}: beyond the largest log time, {} ns", u64::MAX));
    }
    vpd_msgs::rfc3339_ns(t).map_err(|e| format!("{e} (or ns since the Unix epoch)"))
}

pub fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .with_context(|| format!("--size: expected WxH such as 228x228, got '{s}'"))?;
    let w: u32 = w
        .trim()
        .parse()
        .with_context(|| format!("--size: bad width in '{s}'"))?;
    let h: u32 = h
        .trim()
        .parse()
        .with_context(|| format!("--size: bad height in '{s}'"))?;
    anyhow::ensure!(
        (16..=4096).contains(&w) && (16..=4096).contains(&h),
        "--size: expected 16..4096 pixels a side, got '{s}'"
    );
    Ok((w, h))
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let inputs: Vec<&std::path::Path> = crate::outputs::track_file(&a.track).into_iter().collect();
    crate::outputs::file(&a.output, &inputs, a.force)?;
    let track = Track::parse_with(&a.track, a.length, a.max_curvature)?;
    let (w, h) = parse_size(&a.size)?;
    let mut cfg = SynthConfig::new(Arc::new(track));
    cfg.scenario = a.scenario;
    cfg.speed_kmh = a.speed;
    cfg.duration_s = a.duration;
    cfg.seed = a.seed;
    cfg.start_s = a.start;
    cfg.weave = a.weave;
    // Values out of range are usage errors (exit 2), as the library's checks below.
    if !(a.weave_wavelength.is_finite() && a.weave_wavelength >= 0.05) {
        return Err(crate::outputs::usage(format!(
            "--weave-wavelength: expected a scale of at least 0.05, got {}",
            a.weave_wavelength
        )));
    }
    if !(a.bend_damping.is_finite() && a.bend_damping >= 0.0) {
        return Err(crate::outputs::usage(format!(
            "--bend-damping: expected 0 or more, got {}",
            a.bend_damping
        )));
    }
    cfg.weave_wavelength = a.weave_wavelength;
    cfg.bend_damping = a.bend_damping;
    cfg.lead_speed_kmh = a.lead_speed;
    cfg.lead_gap_m = a.lead_gap;
    cfg.camera = Camera::with_size(w, h);
    cfg.camera_rate_hz = a.rate;
    cfg.radar_rate_hz = a.radar_rate;
    cfg.format = match a.format.as_str() {
        "jpeg" | "jpg" => ImageFormat::Jpeg,
        "png" => ImageFormat::Png,
        f => anyhow::bail!("--format: expected jpeg or png, got '{f}'"),
    };
    cfg.jpeg_quality = a.jpeg_quality;
    cfg.start_time_ns = a.start_time;
    // "vpd" whatever the binary's path, so that the same command gives the same bytes anywhere.
    cfg.command_line = std::iter::once("vpd".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ");
    let total = vpd_sim::synth::total_frames(&cfg);
    let pb = crate::progress::bar(total, "synth");
    let stats = match vpd_sim::synth::run(&cfg, &a.output, &mut |n| pb.set_position(n)) {
        Ok(s) => s,
        // A value out of range is a usage error (exit 2).
        Err(vpd_sim::Error::Config(m)) => return Err(crate::outputs::usage(m)),
        Err(e) => return Err(anyhow::Error::from(e).context(format!("writing {}", a.output.display()))),
    };
    pb.finish_and_clear();
    if a.json {
        let mut v = serde_json::to_value(&stats)?;
        v["output"] = serde_json::json!(a.output);
        v["start_time_ns"] = serde_json::json!(cfg.start_time_ns);
        v["start_time"] = serde_json::json!(vpd_msgs::rfc3339(cfg.start_time_ns));
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    eprintln!(
        "wrote {}: {} frames, {} radar scans, {:.1} MB{}{}",
        a.output.display(),
        stats.frames,
        stats.radar_scans,
        stats.bytes as f64 / 1e6,
        stats
            .departed_at_s
            .map(|t| format!("; left the lane at {t:.2} s"))
            .unwrap_or_default(),
        stats
            .collided_at_s
            .map(|t| format!("; collided at {t:.2} s"))
            .unwrap_or_default(),
    );
    Ok(ExitCode::SUCCESS)
}
