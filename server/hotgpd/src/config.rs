//! Layered configuration: built-in defaults (also shipped, commented, as `hotgpd.toml`
//! beside this crate), then the `--config` file, then flags. One name per setting, the
//! same in the file and on the command line.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use serde::Deserialize;

pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";
pub const DEFAULT_DATA_DIR: &str = "./hotgpd-data";
/// Rows per transitions or rollout request; bounds the memory one request can take.
pub const DEFAULT_MAX_BATCH: usize = 1_000_000;
pub const DEFAULT_KEY_PREFIX: &str = "hotgp";
pub const DEFAULT_LOG: &str = "info";

#[derive(Debug, Parser)]
#[command(
    name = "hotgpd",
    version,
    about = "The HOT-GP model server (Zenoh + SQLite)",
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    /// With no subcommand: serve (same flags as `hotgpd serve`).
    #[command(flatten)]
    pub serve: ServeArgs,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve the models in the data directory (the default).
    Serve(ServeArgs),
    /// Time HotGpModel::rollout in-process on a stored model (the Zenoh overhead baseline).
    InprocBench(BenchArgs),
    /// Ask a running hotgpd for its health (`@hotgpd/<instance>/health`); exit 0 if it answers.
    Health(HealthArgs),
}

#[derive(Clone, Debug, Default, Args)]
pub struct ServeArgs {
    /// Zenoh endpoint to listen on [default: tcp/127.0.0.1:7447]
    #[arg(long)]
    pub listen: Option<String>,
    /// Directory of the SQLite database [default: ./hotgpd-data]
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// A full Zenoh config file (JSON5): router endpoints, TLS, authentication. Overrides
    /// the built-in session defaults; --listen applies unless it sets listen endpoints.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// A hotgpd.toml with any of these settings (flags override it)
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Most rows in one transitions or rollout request [default: 1000000]
    #[arg(long)]
    pub max_batch: Option<usize>,
    /// First chunk(s) of every key expression [default: hotgp]
    #[arg(long)]
    pub key_prefix: Option<String>,
    /// tracing filter, e.g. info or hotgpd=debug,zenoh=warn [default: info]
    #[arg(long)]
    pub log: Option<String>,
    /// Serve only these models (repeatable): `<prefix>/<name|*|pattern-$*>`, or a bare name or
    /// pattern under --key-prefix [default: <key-prefix>/*]. See `ownership`.
    // The doc is the --help text, shown verbatim: `<key-prefix>` is a placeholder, not HTML.
    #[allow(rustdoc::invalid_html_tags)]
    #[arg(long = "own", value_name = "PATTERN")]
    pub own: Vec<String>,
    /// This daemon's name in `@hotgpd/<instance>/health` [default: its Zenoh id]
    #[arg(long)]
    pub instance: Option<String>,
}

#[derive(Clone, Debug, Args)]
pub struct HealthArgs {
    /// The daemon's (or a router's) Zenoh endpoint, reached in client mode
    #[arg(long, default_value = DEFAULT_LISTEN)]
    pub connect: String,
    /// A Zenoh config file instead of --connect (routers, TLS, credentials)
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// The daemon's --instance [default: any daemon that answers]
    #[arg(long)]
    pub instance: Option<String>,
    /// Seconds to wait for the answer
    #[arg(long, default_value_t = 5.0)]
    pub timeout: f64,
}

#[derive(Clone, Debug, Args)]
pub struct BenchArgs {
    /// Directory of the SQLite database
    #[arg(long, default_value = DEFAULT_DATA_DIR)]
    pub data_dir: PathBuf,
    /// The model to load (as at restart)
    #[arg(long)]
    pub model: String,
    /// States per rollout call (drawn from the stored transitions)
    #[arg(long, default_value_t = 1000)]
    pub n: usize,
    /// Timed calls
    #[arg(long, default_value_t = 50)]
    pub reps: usize,
    /// Seed of the state draw and of the rollouts
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// tracing filter
    #[arg(long, default_value = "warn")]
    pub log: String,
}

/// The settings a `hotgpd.toml` may hold (all optional; unknown keys are errors).
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub listen: Option<String>,
    pub data_dir: Option<PathBuf>,
    pub zenoh_config: Option<PathBuf>,
    pub max_batch: Option<usize>,
    pub key_prefix: Option<String>,
    pub log: Option<String>,
    pub own: Option<Vec<String>>,
    pub instance: Option<String>,
}

impl FileConfig {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))
    }
}

/// The resolved settings of `serve`.
#[derive(Clone, Debug, PartialEq)]
pub struct Settings {
    pub listen: String,
    pub data_dir: PathBuf,
    pub zenoh_config: Option<PathBuf>,
    pub max_batch: usize,
    pub key_prefix: String,
    pub log: String,
    pub own: Vec<String>,
    pub instance: Option<String>,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            listen: DEFAULT_LISTEN.into(),
            data_dir: DEFAULT_DATA_DIR.into(),
            zenoh_config: None,
            max_batch: DEFAULT_MAX_BATCH,
            key_prefix: DEFAULT_KEY_PREFIX.into(),
            log: DEFAULT_LOG.into(),
            own: Vec::new(),
            instance: None,
        }
    }
}

impl Settings {
    /// Defaults, then the file, then the flags.
    pub fn resolve(args: &ServeArgs) -> anyhow::Result<Self> {
        let file = match &args.config {
            Some(p) => FileConfig::load(p)?,
            None => FileConfig::default(),
        };
        let d = Settings::default();
        let s = Settings {
            listen: args.listen.clone().or(file.listen).unwrap_or(d.listen),
            data_dir: args.data_dir.clone().or(file.data_dir).unwrap_or(d.data_dir),
            zenoh_config: args.zenoh_config.clone().or(file.zenoh_config),
            max_batch: args.max_batch.or(file.max_batch).unwrap_or(d.max_batch),
            key_prefix: args.key_prefix.clone().or(file.key_prefix).unwrap_or(d.key_prefix),
            log: args.log.clone().or(file.log).unwrap_or(d.log),
            own: Some(args.own.clone())
                .filter(|o| !o.is_empty())
                .or(file.own)
                .unwrap_or(d.own),
            instance: args.instance.clone().or(file.instance),
        };
        s.validate()?;
        Ok(s)
    }

    fn validate(&self) -> anyhow::Result<()> {
        if self.max_batch == 0 {
            anyhow::bail!("max_batch must be at least 1");
        }
        let p = &self.key_prefix;
        let chunk_ok = |c: &str| !c.is_empty() && !c.contains(['*', '$', '?', '#']);
        if !p.split('/').all(chunk_ok) {
            anyhow::bail!("key_prefix {p:?} must be one or more non-empty chunks without wildcards");
        }
        Ok(())
    }

    /// The Zenoh config: the `--zenoh-config` file if given, else Zenoh's defaults, with
    /// hotgpd's session defaults applied to every key the file leaves at Zenoh's default:
    /// peer mode, listen only on `listen`, multicast and gossip scouting off, no connect.
    pub fn zenoh_config(&self) -> anyhow::Result<zenoh::Config> {
        let zenoh_default = zenoh::Config::default();
        let mut c = match &self.zenoh_config {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("zenoh config {}: {e}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let listen = serde_json::to_string(&[&self.listen])?;
        // JSON5 values are literals: a string goes in quoted.
        let ours = [
            ("mode", "\"peer\"".to_string()),
            ("listen/endpoints", listen),
            ("connect/endpoints", "[]".to_string()),
            ("scouting/multicast/enabled", "false".to_string()),
            ("scouting/gossip/enabled", "false".to_string()),
        ];
        for (key, value) in ours {
            let given = c.get_json(key).ok() != zenoh_default.get_json(key).ok();
            if !given {
                c.insert_json5(key, &value)
                    .map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))?;
            }
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_default_file_matches_the_built_in_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("hotgpd.toml");
        let args = ServeArgs {
            config: Some(path),
            ..Default::default()
        };
        assert_eq!(Settings::resolve(&args).unwrap(), Settings::default());
    }

    #[test]
    fn flags_override_file_override_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("h.toml");
        std::fs::write(&file, "max_batch = 10\nkey_prefix = \"a/b\"\n").unwrap();
        let args = ServeArgs {
            config: Some(file.clone()),
            max_batch: Some(20),
            ..Default::default()
        };
        let s = Settings::resolve(&args).unwrap();
        assert_eq!((s.max_batch, s.key_prefix.as_str()), (20, "a/b"));
        assert_eq!(s.listen, DEFAULT_LISTEN);
        std::fs::write(&file, "max_btach = 10\n").unwrap();
        assert!(Settings::resolve(&args).is_err(), "unknown keys are rejected");
        let bad = ServeArgs {
            key_prefix: Some("hotgp/*".into()),
            ..Default::default()
        };
        assert!(Settings::resolve(&bad).is_err());
    }

    #[test]
    fn zenoh_defaults_and_file_override() {
        let s = Settings {
            listen: "tcp/127.0.0.1:17447".into(),
            ..Default::default()
        };
        let c = s.zenoh_config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[\"tcp/127.0.0.1:17447\"]");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "false");

        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("z.json5");
        std::fs::write(
            &file,
            "{ mode: 'client', connect: { endpoints: ['tcp/127.0.0.1:7000'] }, listen: { endpoints: ['tcp/127.0.0.1:7001'] } }",
        )
        .unwrap();
        let s = Settings {
            zenoh_config: Some(file),
            ..s
        };
        let c = s.zenoh_config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(c.get_json("connect/endpoints").unwrap(), "[\"tcp/127.0.0.1:7000\"]");
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[\"tcp/127.0.0.1:7001\"]");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
    }
}
