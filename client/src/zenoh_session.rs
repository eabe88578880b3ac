//! Zenoh session settings shared by the agent's transport, its ROS 2 base and the service:
//! peer or client mode with explicit endpoints, multicast scouting off unless asked for.

use anyhow::{Result, anyhow};

/// How to open a zenoh session.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZenohEndpoints {
    /// "peer" or "client".
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
}

impl Default for ZenohEndpoints {
    fn default() -> Self {
        Self {
            mode: "client".into(),
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: false,
        }
    }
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
    pub fn session_config(&self) -> Result<zenoh::Config> {
        anyhow::ensure!(
            self.mode == "peer" || self.mode == "client",
            "zenoh mode must be \"peer\" or \"client\", not {:?}",
            self.mode
        );
        for e in self.listen.iter().chain(&self.connect) {
            anyhow::ensure!(
                e.contains('/'),
                "zenoh endpoint {e:?} is not of the form PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447)"
            );
        }
        let mut c = zenoh::Config::default();
        let json = |v: &Vec<String>| serde_json::to_string(v).unwrap_or_else(|_| "[]".into());
        c.insert_json5("mode", &format!("{:?}", self.mode))
            .map_err(|e| anyhow!("zenoh mode: {e}"))?;
        c.insert_json5(
            "scouting/multicast/enabled",
            if self.multicast_scouting {
                "true"
            } else {
                "false"
            },
        )
        .map_err(|e| anyhow!("zenoh scouting: {e}"))?;
        c.insert_json5("listen/endpoints", &json(&self.listen))
            .map_err(|e| anyhow!("zenoh listen endpoints {:?}: {e}", self.listen))?;
        c.insert_json5("connect/endpoints", &json(&self.connect))
            .map_err(|e| anyhow!("zenoh connect endpoints {:?}: {e}", self.connect))?;
        Ok(c)
    }

    /// Opens a session.
    pub async fn open(&self) -> Result<zenoh::Session> {
        zenoh::open(self.session_config()?)
            .await
            .map_err(|e| anyhow!("cannot open a zenoh session to {:?}: {e}", self.connect))
    }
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
        assert!(bad.session_config().is_err());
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
}
