//! `stereonav certs`: a development certificate authority, a server certificate for the
//! given host names, and one client certificate per robot (its common name the robot id),
//! made with rcgen, so that TLS can be tried in one command. Not for production keys.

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
    Ok(Written { files })
}
