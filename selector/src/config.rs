//! The selector's TOML configuration: service QoS, request limits, math defaults, threads.
//!
//! Every key is optional; `amf-selector print-config` prints the defaults as a starting file.

use std::path::{Path, PathBuf};

use amf_bridge::limits::{Limits, ParamDefaults};
use amf_bridge::transport::Qos;
use serde::{Deserialize, Serialize};

/// The whole configuration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub service: ServiceConfig,
    pub limits: Limits,
    pub defaults: ParamDefaults,
    pub engine: EngineConfig,
}

/// How the service runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Instance name (overridden by `--instance`).
    pub instance: String,
    /// Quality of service of the iceoryx2 services.
    pub qos: Qos,
    /// How often the selector removes the resources of crashed clients, in milliseconds.
    pub cleanup_interval_ms: u64,
    /// Directory backing iceoryx2 shared memory, checked for free space at start-up.
    pub shm_dir: PathBuf,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            instance: amf_bridge::service::DEFAULT_INSTANCE.to_string(),
            qos: Qos::default(),
            cleanup_interval_ms: 1000,
            shm_dir: PathBuf::from("/dev/shm"),
        }
    }
}

/// How the engine computes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EngineConfig {
    /// Worker threads for the dense linear algebra.
    pub threads: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self { threads: 2 }
    }
}

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config file {path} is not valid: {source}")]
    Parse {
        path: PathBuf,
        source: toml::de::Error,
    },
    #[error("config file {path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

impl Config {
    /// Reads `path`, or returns the defaults when `path` is `None`.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.into(),
            source,
        })?;
        let config: Config = toml::from_str(&text).map_err(|source| ConfigError::Parse {
            path: path.into(),
            source,
        })?;
        config.check().map_err(|message| ConfigError::Invalid {
            path: path.into(),
            message,
        })?;
        Ok(config)
    }

    fn check(&self) -> Result<(), String> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.defaults.noise_var) {
            return Err(format!(
                "defaults.noise_var must be finite and > 0, got {}",
                self.defaults.noise_var
            ));
        }
        if !positive(self.defaults.prior_var) {
            return Err(format!(
                "defaults.prior_var must be finite and > 0, got {}",
                self.defaults.prior_var
            ));
        }
        if self.engine.threads == 0 {
            return Err("engine.threads must be at least 1".into());
        }
        if self.service.qos.max_clients == 0 || self.service.qos.max_active_requests_per_client == 0
        {
            return Err(
                "service.qos.max_clients and max_active_requests_per_client must be at least 1"
                    .into(),
            );
        }
        if self.service.cleanup_interval_ms == 0 {
            return Err("service.cleanup_interval_ms must be at least 1".into());
        }
        Ok(())
    }

    /// The configuration as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the configuration always serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip_through_toml() {
        let text = Config::default().to_toml();
        let back: Config = toml::from_str(&text).unwrap();
        assert_eq!(back, Config::default());
    }

    #[test]
    fn unknown_keys_are_refused() {
        assert!(toml::from_str::<Config>("[limits]\nmax_rowz = 3\n").is_err());
    }
}
