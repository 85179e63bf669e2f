//! Layered configuration: built-in defaults (also shipped, commented, as `hotgpd.toml`
//! beside this crate), then the `--config` file, then flags. One name per setting, the
//! same in the file and on the command line.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use serde::Deserialize;

pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";
pub const DEFAULT_DATA_DIR: &str = "./hotgpd-data";
pub const DEFAULT_KEY_PREFIX: &str = "hotgp";
pub const DEFAULT_LOG: &str = "info";
/// Seconds a model may go untouched before its data and weights leave memory.
pub const DEFAULT_IDLE_UNLOAD_SECS: u64 = 600;
/// Bytes kept free under Zenoh's message size limit for the reply's own framing (key
/// expression, encoding, timestamps): a payload of `limit − headroom` always fits.
pub const ZENOH_FRAMING_HEADROOM: usize = 64 * 1024;
/// Zenoh's `transport/link/rx/max_message_size` default (1 GiB in zenoh 1.10.2's
/// DEFAULT_CONFIG.json5): a fragmented message larger than this is dropped by the
/// receiver, silently. Used when the Zenoh config does not say.
pub const ZENOH_DEFAULT_MAX_MESSAGE_SIZE: usize = 1 << 30;

/// Declares every bound once: the [`Limits`] struct and its defaults, the `--max-*` flags
/// ([`LimitArgs`]), the `[limits]` table of the config file ([`FileLimits`]) and the table
/// printed in the README ([`Limits::TABLE`]).
macro_rules! limits {
    ($( $name:ident = $default:literal, $unit:literal, $help:literal; )*) => {
        /// Every size bound hotgpd enforces. Each is a flag (`--max-models`) and a key of
        /// the config file's `[limits]` table; a request past one gets a typed error
        /// before anything large is allocated.
        #[derive(Clone, Debug, PartialEq, Eq)]
        pub struct Limits {
            $( #[doc = $help] pub $name: usize, )*
        }

        impl Default for Limits {
            fn default() -> Self {
                Self { $( $name: $default, )* }
            }
        }

        /// The `--max-*` flags (unset: the file's value, else the default).
        #[derive(Clone, Debug, Default, Args)]
        pub struct LimitArgs {
            $(
                // The default as plain digits: what the flag parses (the source's `1_000` does not).
                #[arg(long, value_name = $unit, help = format!("{} [default: {}]", $help, $default as usize))]
                pub $name: Option<usize>,
            )*
        }

        /// The config file's `[limits]` table (unknown keys are errors).
        #[derive(Clone, Debug, Default, Deserialize, PartialEq)]
        #[serde(deny_unknown_fields)]
        pub struct FileLimits {
            $( pub $name: Option<usize>, )*
        }

        impl Limits {
            /// Defaults, then the file, then the flags.
            pub fn resolve(args: &LimitArgs, file: &FileLimits) -> Self {
                let d = Self::default();
                Self { $( $name: args.$name.or(file.$name).unwrap_or(d.$name), )* }
            }

            /// `(name, default, unit, help)` of every limit, in declaration order.
            pub const TABLE: &'static [(&'static str, usize, &'static str, &'static str)] =
                &[ $( (stringify!($name), $default, $unit, $help), )* ];

            /// Calls `f(name, value)` for every limit.
            pub fn for_each(&self, mut f: impl FnMut(&'static str, usize)) {
                $( f(stringify!($name), self.$name); )*
            }
        }
    };
}

limits! {
    max_request_bytes = 134_217_728, "BYTES",
        "Largest request payload, checked on the raw bytes before decoding (REQUEST_TOO_LARGE). 128 MiB: a 100k-row HalfCheetah push is 33 MB";
    max_batch = 100_000, "ROWS",
        "Most rows in one transitions or rollout request (BATCH_TOO_LARGE)";
    max_reply_bytes = 536_870_912, "BYTES",
        "Largest reply; also capped at Zenoh's transport/link/rx/max_message_size less 64 KiB (REPLY_TOO_LARGE, never silence). 512 MiB";
    max_rollout_bytes = 1_073_741_824, "BYTES",
        "Largest working memory one rollout may need by the server's estimate (rows x (inputs + mean + the covariance its rule builds + the reply)), refused before computing (BATCH_TOO_LARGE). 1 GiB";
    max_models = 1_000, "N",
        "Most models this server stores; creating one more is TOO_MANY_MODELS";
    max_concurrent_fits = 2, "N",
        "Fits running at once over all models (one fit per model at a time regardless)";
    max_queued_fits = 64, "N",
        "Models whose fit waits for a free fit slot; a fit request past it is BUSY";
    max_concurrent_rollouts = 4, "N",
        "Rollouts computing at once";
    max_queued_rollouts = 64, "N",
        "Rollouts waiting for a free rollout slot; one more is BUSY";
    max_state_dim = 512, "N",
        "Largest state_dim (Humanoid-v5: 348) (LIMIT_EXCEEDED)";
    max_action_dim = 128, "N",
        "Largest action_dim (LIMIT_EXCEEDED)";
    max_hidden = 2_048, "N",
        "Widest MLP hidden layer, mlp.hidden and ensemble.mlp.hidden (LIMIT_EXCEEDED)";
    max_layers = 16, "N",
        "Most MLP hidden layers (LIMIT_EXCEEDED)";
    max_members = 32, "N",
        "Most ensemble members, ensemble.members (elites <= members) (LIMIT_EXCEEDED)";
    max_nn_params = 20_000_000, "N",
        "Most NN weights of one model over the mean MLP and every ensemble member (each costs 24 bytes with Adam's moments) (LIMIT_EXCEEDED)";
    max_inducing = 4_096, "N",
        "Most inducing points per latent, gp.num_inducing (LIMIT_EXCEEDED)";
    max_latents = 1_024, "N",
        "Most GP latents, gp.num_latents (default: one per output), and gp.noise_rank (LIMIT_EXCEEDED)";
    max_gp_elements = 67_108_864, "N",
        "Most f64s of one GP's kernel matrices, latents x num_inducing x (num_inducing + gp_subsample) (LIMIT_EXCEEDED). 512 MiB";
    max_gp_subsample = 20_000, "N",
        "Largest gp_subsample, residuals the GP is fit to (LIMIT_EXCEEDED)";
    max_epochs = 10_000, "N",
        "Largest mlp.max_epochs, ensemble.mlp.max_epochs, gp.max_epochs, gp.min_epochs, gp.max_iters, gp.kmeans_iters (LIMIT_EXCEEDED)";
    max_transitions = 2_000_000, "ROWS",
        "Largest per-model FIFO capacity a model config may ask for, max_transitions (default 110000) (LIMIT_EXCEEDED)";
    max_hucrl_samples = 64, "N",
        "Largest hucrl_search.num_samples: each sample is one more prediction of every row (LIMIT_EXCEEDED)";
}

/// Zenoh's receive limit in `c` (`transport/link/rx/max_message_size`): a larger message
/// is dropped by the receiving side without an error.
pub fn zenoh_max_message_size(c: &zenoh::Config) -> usize {
    c.get_json("transport/link/rx/max_message_size")
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(ZENOH_DEFAULT_MAX_MESSAGE_SIZE)
}

impl Limits {
    /// These limits with the request and reply caps lowered to what a Zenoh link whose
    /// `max_message_size` is `transport_max` delivers (less [`ZENOH_FRAMING_HEADROOM`]):
    /// a reply the transport would drop becomes REPLY_TOO_LARGE instead. The peers'
    /// limits are assumed to be this one (Zenoh's default unless configured).
    pub fn within_transport(mut self, transport_max: usize) -> Self {
        let cap = transport_max.saturating_sub(ZENOH_FRAMING_HEADROOM).max(1);
        self.max_reply_bytes = self.max_reply_bytes.min(cap);
        self.max_request_bytes = self.max_request_bytes.min(cap);
        self
    }

    /// Every limit must be at least 1, except the queue lengths (0: no queue, BUSY as
    /// soon as every slot is taken).
    pub fn validate(&self) -> anyhow::Result<()> {
        for &(name, _, _, _) in Self::TABLE {
            let value = self.get(name).unwrap_or(0);
            let may_be_zero = matches!(name, "max_queued_fits" | "max_queued_rollouts");
            if value == 0 && !may_be_zero {
                anyhow::bail!("limit {name} must be at least 1");
            }
        }
        Ok(())
    }

    /// A limit by name.
    pub fn get(&self, name: &str) -> Option<usize> {
        let mut out = None;
        self.for_each(|n, v| {
            if n == name {
                out = Some(v);
            }
        });
        out
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "hotgpd",
    version = crate::BUILD,
    about = "The HOT-GP model server (Zenoh + SQLite)",
    after_help = "Bounds: a request past a limit gets a typed error (its code in parentheses) \
                  and the server keeps serving. Besides the flags above, each model keeps at \
                  most its config's max_transitions (default 110000) transitions, oldest \
                  evicted first, and leaves memory after --idle-unload-secs without a \
                  request. The table of every bound: docs/service.md, \"Bounds\".",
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
    Serve(Box<ServeArgs>),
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
    /// Seconds without a request after which a model's data and weights leave memory
    /// (loaded back from SQLite on its next request) [default: 600]
    #[arg(long, value_name = "SECONDS")]
    pub idle_unload_secs: Option<u64>,
    #[command(
        flatten,
        next_help_heading = "Limits (each also a key of the config file's [limits] table)"
    )]
    pub limits: LimitArgs,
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

/// The settings a `hotgpd.toml` may hold (all optional; unknown keys are errors).
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub listen: Option<String>,
    pub data_dir: Option<PathBuf>,
    pub zenoh_config: Option<PathBuf>,
    pub key_prefix: Option<String>,
    pub log: Option<String>,
    pub idle_unload_secs: Option<u64>,
    #[serde(default)]
    pub limits: FileLimits,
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
    pub key_prefix: String,
    pub log: String,
    pub idle_unload_secs: u64,
    pub limits: Limits,
    pub own: Vec<String>,
    pub instance: Option<String>,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            listen: DEFAULT_LISTEN.into(),
            data_dir: DEFAULT_DATA_DIR.into(),
            zenoh_config: None,
            key_prefix: DEFAULT_KEY_PREFIX.into(),
            log: DEFAULT_LOG.into(),
            idle_unload_secs: DEFAULT_IDLE_UNLOAD_SECS,
            limits: Limits::default(),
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
            key_prefix: args.key_prefix.clone().or(file.key_prefix).unwrap_or(d.key_prefix),
            log: args.log.clone().or(file.log).unwrap_or(d.log),
            idle_unload_secs: args
                .idle_unload_secs
                .or(file.idle_unload_secs)
                .unwrap_or(d.idle_unload_secs),
            limits: Limits::resolve(&args.limits, &file.limits),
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
        self.limits.validate()?;
        if self.idle_unload_secs == 0 {
            anyhow::bail!("idle_unload_secs must be at least 1");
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
        let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("hotgpd.toml")).unwrap();
        for (name, default, _, _) in Limits::TABLE {
            assert!(
                text.contains(&format!("\n{name} = {default}\n")),
                "hotgpd.toml lists {name} = {default}"
            );
        }
    }

    #[test]
    fn the_service_docs_list_every_limit_with_its_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/service.md");
        let text = std::fs::read_to_string(path).unwrap();
        let bounds = &text[text.find("## Bounds").expect("docs/service.md has a Bounds section")..];
        for (name, default, _, _) in Limits::TABLE {
            let flag = name.replace('_', "-");
            assert!(
                bounds.contains(&format!("| `{name}` | {default} | `--{flag}` |")),
                "docs/service.md's Bounds table lists {name} = {default}"
            );
        }
    }

    #[test]
    fn help_lists_every_limit_with_a_default_the_flag_parses() {
        use clap::CommandFactory;
        let help = Cli::command().render_help().to_string();
        for (name, default, _, _) in Limits::TABLE {
            let flag = format!("--{}", name.replace('_', "-"));
            let line = help
                .lines()
                .find(|l| l.trim_start().starts_with(&format!("{flag} ")))
                .unwrap_or_else(|| panic!("--help lists {flag}"));
            // The printed default, given back to the flag, is the default.
            let shown = line
                .rsplit_once("[default: ")
                .and_then(|(_, rest)| rest.strip_suffix(']'))
                .unwrap_or_else(|| panic!("{line}"));
            let cli = Cli::try_parse_from(["hotgpd", flag.as_str(), shown])
                .unwrap_or_else(|e| panic!("{flag} {shown} does not parse: {e}"));
            let limits = Limits::resolve(&cli.serve.limits, &FileLimits::default());
            assert_eq!(limits.get(name), Some(*default), "{line}");
        }
        let per_model = crate::modelconf::DEFAULT_MAX_TRANSITIONS;
        assert!(
            help.contains(&format!("max_transitions (default {per_model})")),
            "{help}"
        );
    }

    #[test]
    fn limits_are_capped_by_the_transport() {
        let l = Limits::default().within_transport(1 << 20);
        assert_eq!(l.max_reply_bytes, (1 << 20) - ZENOH_FRAMING_HEADROOM);
        assert_eq!(l.max_request_bytes, (1 << 20) - ZENOH_FRAMING_HEADROOM);
        let d = Limits::default().within_transport(ZENOH_DEFAULT_MAX_MESSAGE_SIZE);
        assert_eq!(d.max_reply_bytes, Limits::default().max_reply_bytes);
        let mut c = zenoh::Config::default();
        assert_eq!(zenoh_max_message_size(&c), ZENOH_DEFAULT_MAX_MESSAGE_SIZE);
        c.insert_json5("transport/link/rx/max_message_size", "1048576").unwrap();
        assert_eq!(zenoh_max_message_size(&c), 1 << 20);
    }

    #[test]
    fn flags_override_file_override_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("h.toml");
        std::fs::write(
            &file,
            "key_prefix = \"a/b\"\n[limits]\nmax_batch = 10\nmax_models = 7\n",
        )
        .unwrap();
        let args = ServeArgs {
            config: Some(file.clone()),
            limits: LimitArgs {
                max_batch: Some(20),
                ..Default::default()
            },
            ..Default::default()
        };
        let s = Settings::resolve(&args).unwrap();
        assert_eq!((s.limits.max_batch, s.key_prefix.as_str()), (20, "a/b"));
        assert_eq!(s.limits.max_models, 7);
        assert_eq!(s.limits.max_hidden, Limits::default().max_hidden);
        assert_eq!(s.listen, DEFAULT_LISTEN);
        std::fs::write(&file, "max_btach = 10\n").unwrap();
        assert!(Settings::resolve(&args).is_err(), "unknown keys are rejected");
        std::fs::write(&file, "[limits]\nmax_modles = 10\n").unwrap();
        assert!(Settings::resolve(&args).is_err(), "unknown limits are rejected");
        std::fs::write(&file, "[limits]\nmax_models = 0\n").unwrap();
        assert!(Settings::resolve(&args).is_err(), "a zero limit is rejected");
        std::fs::write(&file, "[limits]\nmax_queued_fits = 0\n").unwrap();
        assert!(Settings::resolve(&args).is_ok(), "an empty queue is allowed");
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
