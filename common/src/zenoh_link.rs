//! Zenoh sessions and key expressions, shared by the service's Zenoh transport, the agent's
//! transport and its ROS 2 base: peer or client mode with explicit endpoints, multicast
//! scouting off unless asked for.
//!
//! Key expressions under a prefix (default `stereonav`), one robot per `<robot>`:
//! - `<prefix>/<robot>/frames`: `StereoFrame`s from the robot;
//! - `<prefix>/<robot>/results`: `FrameResult`s to the robot;
//! - `<prefix>/<robot>/errors`: why a frame got no result (UTF-8 text);
//! - `<prefix>/<robot>/calibration`: a queryable answering `CalibrationState`;
//! - `<prefix>/<robot>/state`: the robot's state as the fleet's replicas hand it over
//!   (`RobotStateSnapshot`), published and queryable;
//! - `<prefix>/@robot/<robot>`: a liveliness token, alive while the robot streams;
//! - `<prefix>/@replica/<replica>`: a liveliness token, alive while a service replica runs;
//! - `<prefix>/@fleet/load/<replica>`: a replica's load (JSON), published every second;
//! - `<prefix>/@fleet/reset/<robot>`: a queryable of the robot's owner that resets its
//!   calibration and answers `CalibrationState` (REST and gRPC on any replica ask it).

use std::path::{Path, PathBuf};

/// Why a Zenoh session cannot be configured or opened.
#[derive(Debug, thiserror::Error)]
pub enum ZenohLinkError {
    #[error("zenoh mode must be \"peer\" or \"client\", not {0:?}")]
    Mode(String),
    #[error("zenoh endpoint {0:?} is not of the form PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447)")]
    Endpoint(String),
    #[error("zenoh key prefix {0:?} is not a plain key (no *, $, ?, #; not empty)")]
    KeyPrefix(String),
    #[error(
        "{what} {id:?} is not a plain key chunk (1 to 128 characters, no /, *, $, ?, #, @ first)"
    )]
    KeyChunk { what: &'static str, id: String },
    #[error("the zenoh link lease must be at least 1 ms")]
    Lease,
    /// Zenoh's own errors are boxed trait objects: kept as their message.
    #[error("zenoh {what}: {message}")]
    Zenoh { what: String, message: String },
}

/// How to open a zenoh session.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohEndpoints {
    /// "peer" or "client".
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
    /// Certificates for `tls/` endpoints.
    pub tls: Option<ZenohTls>,
    /// Zenoh's access control: the JSON5 object of its `access_control` setting (rules,
    /// subjects such as certificate common names, policies); `None`: none.
    pub access_control: Option<String>,
    /// Zenoh's link lease (`transport/link/tx/lease`), milliseconds: a peer that goes
    /// silent this long is taken for gone and its liveliness tokens with it. `None`:
    /// Zenoh's default, 10 000 ms.
    pub lease_ms: Option<u64>,
}

impl Default for ZenohEndpoints {
    fn default() -> Self {
        Self {
            mode: "client".into(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
            tls: None,
            access_control: None,
            lease_ms: None,
        }
    }
}

/// The certificates of Zenoh's TLS links (`transport/link/tls/*`), PEM files.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohTls {
    /// The CA that signed the other side's certificate (the server's for a connector, the
    /// clients' with `mtls` for a listener).
    pub root_ca: Option<PathBuf>,
    /// This side's certificate and key, for listening (a service) and for connecting with
    /// a client certificate (a robot under mTLS).
    pub certificate: Option<PathBuf>,
    pub private_key: Option<PathBuf>,
    /// Mutual TLS (Zenoh's `enable_mtls`): a listener asks connectors for a certificate
    /// the CA signed (its common name is then the subject access control matches), and a
    /// connector presents `certificate` (it does not otherwise).
    pub mtls: bool,
}

impl ZenohEndpoints {
    /// A client of the router or peer at `endpoint` (e.g. `tcp/192.168.1.10:7447`).
    pub fn client_of(endpoint: &str) -> Self {
        Self {
            connect: vec![endpoint.to_owned()],
            ..Default::default()
        }
    }

    /// The zenoh configuration.
    pub fn session_config(&self) -> Result<zenoh::Config, ZenohLinkError> {
        if self.mode != "peer" && self.mode != "client" {
            return Err(ZenohLinkError::Mode(self.mode.clone()));
        }
        if let Some(e) = self
            .listen
            .iter()
            .chain(&self.connect)
            .find(|e| !e.contains('/'))
        {
            return Err(ZenohLinkError::Endpoint(e.clone()));
        }
        let mut c = zenoh::Config::default();
        let set = |c: &mut zenoh::Config, key: &str, value: String, what: String| {
            c.insert_json5(key, &value)
                .map_err(|e| ZenohLinkError::Zenoh {
                    what,
                    message: e.to_string(),
                })
        };
        set(&mut c, "mode", format!("{:?}", self.mode), "mode".into())?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            self.multicast_scouting.to_string(),
            "scouting".into(),
        )?;
        set(
            &mut c,
            "listen/endpoints",
            json_list(&self.listen),
            format!("listen endpoints {:?}", self.listen),
        )?;
        set(
            &mut c,
            "connect/endpoints",
            json_list(&self.connect),
            format!("connect endpoints {:?}", self.connect),
        )?;
        if let Some(tls) = &self.tls {
            let path =
                |p: &Path| serde_json::to_string(&p.display().to_string()).unwrap_or_default();
            let mut keys = vec![("enable_mtls", tls.mtls.to_string())];
            if let Some(ca) = &tls.root_ca {
                keys.push(("root_ca_certificate", path(ca)));
            }
            if let (Some(cert), Some(key)) = (&tls.certificate, &tls.private_key) {
                keys.extend([
                    ("listen_certificate", path(cert)),
                    ("listen_private_key", path(key)),
                    ("connect_certificate", path(cert)),
                    ("connect_private_key", path(key)),
                ]);
            }
            for (key, value) in keys {
                set(
                    &mut c,
                    &format!("transport/link/tls/{key}"),
                    value,
                    format!("TLS setting {key}"),
                )?;
            }
        }
        if let Some(lease) = self.lease_ms {
            if lease == 0 {
                return Err(ZenohLinkError::Lease);
            }
            set(
                &mut c,
                "transport/link/tx/lease",
                lease.to_string(),
                format!("link lease {lease} ms"),
            )?;
        }
        if let Some(acl) = &self.access_control {
            set(
                &mut c,
                "access_control",
                acl.clone(),
                "access control".into(),
            )?;
        }
        Ok(c)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session, ZenohLinkError> {
        zenoh::open(self.session_config()?)
            .await
            .map_err(|e| ZenohLinkError::Zenoh {
                what: format!("session to {:?}", self.connect),
                message: e.to_string(),
            })
    }
}

/// A list of endpoint strings as JSON (a list of strings always serializes).
fn json_list(v: &[String]) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "[]".into())
}

/// The key expressions of one robot under a prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotKeys {
    base: String,
}

impl RobotKeys {
    /// The keys of `robot` under `prefix`; the prefix must be a plain key.
    pub fn new(prefix: &str, robot: &str) -> Result<Self, ZenohLinkError> {
        check_prefix(prefix)?;
        Ok(Self {
            base: format!("{prefix}/{robot}"),
        })
    }

    pub fn frames(&self) -> String {
        format!("{}/frames", self.base)
    }

    pub fn results(&self) -> String {
        format!("{}/results", self.base)
    }

    pub fn errors(&self) -> String {
        format!("{}/errors", self.base)
    }

    pub fn calibration(&self) -> String {
        format!("{}/calibration", self.base)
    }

    pub fn state(&self) -> String {
        format!("{}/state", self.base)
    }
}

/// The liveliness token of a streaming robot, `<prefix>/@robot/<robot>`.
pub fn robot_token(prefix: &str, robot: &str) -> String {
    format!("{prefix}/@robot/{robot}")
}

/// The liveliness token of a service replica, `<prefix>/@replica/<replica>`.
pub fn replica_token(prefix: &str, replica: &str) -> String {
    format!("{prefix}/@replica/{replica}")
}

/// A robot or replica id usable as one key chunk: 1 to 128 characters, none of `/*$?#`,
/// not starting with `@` (Zenoh's verbatim chunks).
pub fn check_chunk(what: &'static str, id: &str) -> Result<(), ZenohLinkError> {
    if id.is_empty()
        || id.len() > 128
        || id.contains(['/', '*', '$', '?', '#'])
        || id.starts_with('@')
    {
        return Err(ZenohLinkError::KeyChunk {
            what,
            id: id.to_owned(),
        });
    }
    Ok(())
}

/// A prefix is a plain key: not empty, no wildcards or verbatim chunks.
pub fn check_prefix(prefix: &str) -> Result<(), ZenohLinkError> {
    if prefix.is_empty() || prefix.contains(['*', '$', '?', '#']) {
        return Err(ZenohLinkError::KeyPrefix(prefix.to_owned()));
    }
    Ok(())
}

/// The robot id in `<prefix>/<robot>/<leaf>`.
pub fn robot_of(key: &str, prefix: &str) -> Option<String> {
    let rest = key.strip_prefix(prefix)?.strip_prefix('/')?;
    let (robot, _) = rest.split_once('/')?;
    (!robot.is_empty()).then(|| robot.to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_mode_and_endpoint() {
        let bad = ZenohEndpoints {
            mode: "router".into(),
            ..Default::default()
        };
        assert!(matches!(bad.session_config(), Err(ZenohLinkError::Mode(m)) if m == "router"));
        let err = ZenohEndpoints::client_of("127.0.0.1:7447")
            .session_config()
            .expect_err("no protocol");
        assert!(err.to_string().contains("PROTOCOL/ADDRESS"), "{err}");
        assert!(
            ZenohEndpoints::client_of("tcp/127.0.0.1:7447")
                .session_config()
                .is_ok()
        );
    }

    #[test]
    fn keys_of_a_robot() {
        let k = RobotKeys::new("stereonav", "scout-1").expect("plain prefix");
        assert_eq!(k.frames(), "stereonav/scout-1/frames");
        assert_eq!(k.calibration(), "stereonav/scout-1/calibration");
        assert_eq!(
            robot_of(&k.results(), "stereonav").as_deref(),
            Some("scout-1")
        );
        assert_eq!(robot_of("stereonav/frames", "stereonav"), None);
        assert!(RobotKeys::new("a/*", "r").is_err());
        assert!(RobotKeys::new("", "r").is_err());
    }
}
