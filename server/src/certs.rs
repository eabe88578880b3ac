//! `stereonav certs`: a development certificate authority, a server certificate for the
//! given host names, and one client certificate per robot (its common name the robot id),
//! made with rcgen, so that TLS can be tried in one command. Not for production keys.
//!
//! Beside them, `zenoh-acl.json5`: Zenoh access control ([`zenoh_acl`]) that confines each
//! robot's certificate to its own keys, for `serve --zenoh-acl`.

use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};
use std::path::{Path, PathBuf};

/// Why the certificates cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum CertsError {
    #[error("cannot make a certificate")]
    Generate(#[from] rcgen::Error),
    #[error("cannot write {}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("robot id {0:?} cannot name a certificate (1 to 128 letters, digits, '-', '_', '.')")]
    RobotId(String),
}

/// The files written, in the order written.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Written {
    pub files: Vec<PathBuf>,
}

fn write(dir: &Path, name: &str, text: &str, files: &mut Vec<PathBuf>) -> Result<(), CertsError> {
    let path = dir.join(name);
    std::fs::write(&path, text).map_err(|source| CertsError::Write {
        path: path.clone(),
        source,
    })?;
    files.push(path);
    Ok(())
}

fn plain_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 128
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// Writes `ca.pem`/`ca.key`, `server.pem`/`server.key` (valid for `hosts`: names or IP
/// addresses) and `<robot>.pem`/`<robot>.key` for each robot into `dir`.
pub fn make(dir: &Path, robots: &[String], hosts: &[String]) -> Result<Written, CertsError> {
    if let Some(bad) = robots.iter().find(|r| !plain_id(r)) {
        return Err(CertsError::RobotId(bad.clone()));
    }
    std::fs::create_dir_all(dir).map_err(|source| CertsError::Write {
        path: dir.to_owned(),
        source,
    })?;
    let mut files = Vec::new();
    let mut ca_params = CertificateParams::new(Vec::<String>::new())?;
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(DnType::CommonName, "stereonav development CA");
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate()?)?;
    write(dir, "ca.pem", &ca.pem(), &mut files)?;
    write(dir, "ca.key", &ca.key().serialize_pem(), &mut files)?;

    let mut server = CertificateParams::new(hosts.to_vec())?;
    server.distinguished_name.push(
        DnType::CommonName,
        hosts.first().map_or("stereonav", String::as_str),
    );
    server.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    let key = KeyPair::generate()?;
    write(
        dir,
        "server.pem",
        &server.signed_by(&key, &ca)?.pem(),
        &mut files,
    )?;
    write(dir, "server.key", &key.serialize_pem(), &mut files)?;

    for robot in robots {
        let mut client = CertificateParams::new(Vec::<String>::new())?;
        client
            .distinguished_name
            .push(DnType::CommonName, robot.as_str());
        client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
        let key = KeyPair::generate()?;
        write(
            dir,
            &format!("{robot}.pem"),
            &client.signed_by(&key, &ca)?.pem(),
            &mut files,
        )?;
        write(
            dir,
            &format!("{robot}.key"),
            &key.serialize_pem(),
            &mut files,
        )?;
    }
    write(
        dir,
        "zenoh-acl.json5",
        &zenoh_acl(robots, DEFAULT_KEY_PREFIX),
        &mut files,
    )?;
    Ok(Written { files })
}

/// The service's default Zenoh key prefix.
const DEFAULT_KEY_PREFIX: &str = "stereonav";

/// Every message kind Zenoh's access control filters.
const ACL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
];

/// Zenoh access control (its `access_control` object, as JSON, which is JSON5) for a
/// service that robots reach with client certificates: by default everything is denied;
/// what a robot sends (ingress: frames, subscriptions, queries) is allowed only under its
/// own `<prefix>/<robot>/**` and its token `<prefix>/@robot/<robot>`, its certificate's common name being the robot id; what the
/// service sends a robot (egress) is allowed under `<prefix>/**`, which reaches the robot
/// only where it could subscribe or query, so under its own keys.
pub fn zenoh_acl(robots: &[String], prefix: &str) -> String {
    let mut rules = vec![serde_json::json!({
        "id": "service-to-robots",
        "messages": ACL_MESSAGES,
        "flows": ["egress"],
        "permission": "allow",
        "key_exprs": [format!("{prefix}/**")],
    })];
    let (mut subjects, mut policies) = (Vec::new(), Vec::new());
    for robot in robots {
        rules.push(serde_json::json!({
            "id": format!("{robot}-own-keys"),
            "messages": ACL_MESSAGES,
            "flows": ["ingress"],
            "permission": "allow",
            // Its keys, and its liveliness token for a fleet of replicas.
            "key_exprs": [format!("{prefix}/{robot}/**"), format!("{prefix}/@robot/{robot}")],
        }));
        subjects.push(serde_json::json!({
            "id": robot,
            "cert_common_names": [robot],
        }));
        policies.push(serde_json::json!({
            "id": robot,
            "rules": [format!("{robot}-own-keys"), "service-to-robots"],
            "subjects": [robot],
        }));
    }
    let acl = serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    });
    serde_json::to_string_pretty(&acl).unwrap_or_default() + "\n"
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_deployed_acl_is_the_one_certs_writes() {
        let robots = ["scout-1".to_owned(), "scout-2".to_owned()];
        assert_eq!(
            include_str!("../../deploy/zenoh/acl.json5"),
            zenoh_acl(&robots, DEFAULT_KEY_PREFIX),
            "deploy/zenoh/acl.json5 is stereonav certs' file for scout-1 and scout-2"
        );
    }

    #[test]
    fn each_robot_is_confined_to_its_own_keys() -> Result<(), Box<dyn std::error::Error>> {
        let acl: serde_json::Value =
            serde_json::from_str(&zenoh_acl(&["a".into(), "b".into()], "p"))?;
        assert_eq!(acl["default_permission"], "deny");
        let rule = |id: &str| {
            acl["rules"]
                .as_array()
                .and_then(|r| r.iter().find(|r| r["id"] == id))
                .cloned()
        };
        let own = rule("b-own-keys").ok_or("no rule for b")?;
        assert_eq!(
            own["key_exprs"],
            serde_json::json!(["p/b/**", "p/@robot/b"])
        );
        assert_eq!(own["flows"], serde_json::json!(["ingress"]));
        assert_eq!(
            acl["subjects"][1],
            serde_json::json!({"id": "b", "cert_common_names": ["b"]})
        );
        Ok(())
    }
}
