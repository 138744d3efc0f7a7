use clap::Args as ClapArgs;
use std::path::PathBuf;
use std::process::ExitCode;

/// Summarise any MCAP file: profile, library, time range; per topic its schema, encodings, count,
/// rate and gaps longer than 3x the median period; chunks and compression.
#[derive(ClapArgs)]
pub struct Args {
    /// MCAP files to describe.
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    /// Print JSON (one object per file, in an array when several).
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    let mut infos = Vec::new();
    let mut failed = false;
    for f in &a.files {
        match vpd_log::info::info(f) {
            Ok(i) => infos.push(i),
            Err(e) => {
                if a.files.len() == 1 {
                    return Err(e.into());
                }
                eprintln!("error: {e}");
                failed = true;
            }
        }
    }
    if a.json {
        let out = if infos.len() == 1 && a.files.len() == 1 {
            serde_json::to_string_pretty(&infos[0])?
        } else {
            serde_json::to_string_pretty(&infos)?
        };
        println!("{out}");
    } else {
        for (i, info) in infos.iter().enumerate() {
            if i > 0 {
                println!();
            }
            print!("{}", info.to_text());
        }
    }
    Ok(if failed {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}
