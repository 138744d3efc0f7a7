//! The topic and log-time selection flags, one definition for every command that reads part of a
//! log (`cat`, `filter`, `merge`, `infer`, `replay`, `label import`), parsed by
//! [`vpd_log::copy::TimeArg`] and resolved by `vpd_log::copy`.
use clap::Args as ClapArgs;
use std::path::Path;
use vpd_log::copy::{Selection, TimeArg};

/// `--start` and `--end`.
#[derive(ClapArgs, Clone, Default)]
pub struct RangeArgs {
    /// Only messages with log time at or after TIME: seconds from the log's first message (12.5,
    /// 12.5s) or an absolute log time in ns (1700000000000000000ns; a bare integer of 10^12 or
    /// more is ns too). Past the log's end: an empty range.
    #[arg(long, value_name = "TIME")]
    pub start: Option<TimeArg>,
    /// Only messages with log time before TIME (same forms as --start).
    #[arg(long, value_name = "TIME")]
    pub end: Option<TimeArg>,
}

impl RangeArgs {
    pub fn is_set(&self) -> bool {
        self.start.is_some() || self.end.is_some()
    }

    /// The range, refused (exit 2) when --end is before --start in the same form.
    pub fn checked(&self) -> anyhow::Result<(Option<TimeArg>, Option<TimeArg>)> {
        if let (Some(s), Some(e)) = (self.start, self.end) {
            let bad = match (s, e) {
                (TimeArg::FromStart(a), TimeArg::FromStart(b)) => b < a,
                (TimeArg::Absolute(a), TimeArg::Absolute(b)) => b < a,
                _ => false,
            };
            if bad {
                return Err(crate::outputs::usage(format!(
                    "--end {e} is before --start {s}: expected a range"
                )));
            }
        }
        Ok((self.start, self.end))
    }

    /// The range as log times `[start, end)` in the log at `path` (seconds counted from its first
    /// message).
    pub fn resolve(&self, path: &Path) -> anyhow::Result<(Option<u64>, Option<u64>)> {
        let (start, end) = self.checked()?;
        if start.is_none() && end.is_none() {
            return Ok((None, None));
        }
        Ok(vpd_log::copy::resolve_range(path, start, end)?)
    }
}

/// `--topic`, `--exclude-topic`, `--start` and `--end`.
#[derive(ClapArgs, Clone, Default)]
pub struct SelectArgs {
    /// A topic to keep, by name or glob (`/camera/*`; `*` matches any characters, `/` too,
    /// `?` one). Repeatable; default every topic.
    #[arg(long = "topic", short = 't', value_name = "NAME_OR_GLOB")]
    pub topics: Vec<String>,
    /// A topic to leave out, by name or glob (applied after --topic). Repeatable.
    #[arg(long = "exclude-topic", short = 'x', value_name = "NAME_OR_GLOB")]
    pub exclude: Vec<String>,
    #[command(flatten)]
    pub range: RangeArgs,
}

impl SelectArgs {
    pub fn selection(&self) -> anyhow::Result<Selection> {
        let (start, end) = self.range.checked()?;
        Ok(Selection {
            topics: self.topics.clone(),
            exclude: self.exclude.clone(),
            start,
            end,
        })
    }
}
