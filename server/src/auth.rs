//! Who may do what: bearer tokens from TOKENS.toml, each with a role.
//!
//! TOKENS.toml holds `[[token]]` entries with `name`, `sha256` (the hex SHA-256 digest of
//! the token: the token itself is never stored), `role` = `robot` | `operator` | `admin`,
//! and `robot_id` for robots. A token travels as `authorization: Bearer <token>` (gRPC
//! metadata, HTTP header); its digest is compared with every entry's in constant time.
//!
//! A robot may stream frames only under its own robot id and read only its own
//! calibration; operators read everything; only admins reset a calibration. Without
//! tokens every caller may do everything: the service then listens on loopback only,
//! unless told otherwise (`--allow-unauthenticated`).

use serde::Deserialize;
use sha2::{Digest as _, Sha256};
use std::path::{Path, PathBuf};
use subtle::ConstantTimeEq as _;

/// What a caller may be allowed to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action<'a> {
    /// Send frames as this robot.
    Stream(&'a str),
    /// Read this robot's calibration and state.
    ReadRobot(&'a str),
    /// List every robot, read the metrics.
    ReadAll,
    /// Reset a robot's calibration.
    Reset,
}

/// A token's role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Robot,
    Operator,
    Admin,
}

/// Who a valid token names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    pub name: String,
    pub role: Role,
    /// The robot a robot token streams as.
    pub robot_id: Option<String>,
}

impl Identity {
    /// Whether this identity may do `action`.
    pub fn may(&self, action: Action<'_>) -> bool {
        match (self.role, action) {
            (Role::Admin, _) => true,
            (Role::Operator, Action::ReadRobot(_) | Action::ReadAll) => true,
            (Role::Operator, Action::Stream(_) | Action::Reset) => false,
            (Role::Robot, Action::Stream(id) | Action::ReadRobot(id)) => {
                self.robot_id.as_deref() == Some(id)
            }
            (Role::Robot, Action::ReadAll | Action::Reset) => false,
        }
    }
}

/// Why a request is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Denied {
    /// No credentials, or credentials that name no one (gRPC `UNAUTHENTICATED`, HTTP 401).
    #[error("{0}")]
    Unauthenticated(&'static str),
    /// Valid credentials that do not allow it (gRPC `PERMISSION_DENIED`, HTTP 403).
    #[error("{name} ({role:?}) may not {what}")]
    Forbidden {
        name: String,
        role: Role,
        what: String,
    },
}

/// Why TOKENS.toml cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TokensError {
    #[error("cannot read {}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} is not a valid TOKENS.toml", path.display())]
    Parse {
        path: PathBuf,
        #[source]
        source: toml::de::Error,
    },
    #[error("token {name:?}: sha256 must be 64 hex digits (the SHA-256 digest of the token)")]
    Digest { name: String },
    #[error("token {name:?}: a robot token needs robot_id, and only a robot token has one")]
    RobotId { name: String },
    #[error("{} has no [[token]] entries", path.display())]
    Empty { path: PathBuf },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TokensFile {
    #[serde(default)]
    token: Vec<TokenEntry>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenEntry {
    name: String,
    sha256: String,
    role: Role,
    robot_id: Option<String>,
}

/// The service's access rule: tokens, or none (every caller may do everything).
#[derive(Debug, Clone, Default)]
pub struct Auth {
    tokens: Vec<([u8; 32], Identity)>,
    /// Client certificates (mTLS) authenticate robots: a caller needs a token or one.
    client_certificates: bool,
}

impl Auth {
    /// No authentication: every caller may do everything.
    pub fn open() -> Self {
        Self::default()
    }

    /// Whether callers must authenticate.
    pub fn enabled(&self) -> bool {
        !self.tokens.is_empty() || self.client_certificates
    }

    /// Robots may also authenticate with a client certificate (`--client-ca`).
    pub fn with_client_certificates(mut self) -> Self {
        self.client_certificates = true;
        self
    }

    /// The identity of a caller: its token when it sends one, else the robot its verified
    /// client certificate names (`certificate_name`, the certificate's common name).
    pub fn caller(
        &self,
        authorization: Option<&str>,
        certificate_name: Option<String>,
    ) -> Result<Option<Identity>, Denied> {
        match (authorization, certificate_name) {
            (None, Some(name)) if self.client_certificates => Ok(Some(Identity {
                name: format!("certificate {name}"),
                role: Role::Robot,
                robot_id: Some(name),
            })),
            (authorization, _) => Ok(self.identify(authorization)?.cloned()),
        }
    }

    /// Reads TOKENS.toml.
    pub fn from_tokens_file(path: &Path) -> Result<Self, TokensError> {
        let text = std::fs::read_to_string(path).map_err(|source| TokensError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_tokens_text(&text, path)
    }

    /// Parses the text of TOKENS.toml; `path` names it in errors.
    pub fn from_tokens_text(text: &str, path: &Path) -> Result<Self, TokensError> {
        let file: TokensFile = toml::from_str(text).map_err(|source| TokensError::Parse {
            path: path.to_owned(),
            source,
        })?;
        if file.token.is_empty() {
            return Err(TokensError::Empty {
                path: path.to_owned(),
            });
        }
        let tokens = file
            .token
            .into_iter()
            .map(|t| {
                let digest = hex::decode(t.sha256.trim())
                    .ok()
                    .and_then(|d| <[u8; 32]>::try_from(d).ok())
                    .ok_or_else(|| TokensError::Digest {
                        name: t.name.clone(),
                    })?;
                if (t.role == Role::Robot) != t.robot_id.is_some() {
                    return Err(TokensError::RobotId { name: t.name });
                }
                Ok((
                    digest,
                    Identity {
                        name: t.name,
                        role: t.role,
                        robot_id: t.robot_id,
                    },
                ))
            })
            .collect::<Result<_, _>>()?;
        Ok(Self {
            tokens,
            client_certificates: false,
        })
    }

    /// The identity of an `authorization` header's value (`Bearer <token>`); `Ok(None)`
    /// without authentication.
    pub fn identify(&self, authorization: Option<&str>) -> Result<Option<&Identity>, Denied> {
        if !self.enabled() {
            return Ok(None);
        }
        let header = authorization.ok_or(Denied::Unauthenticated(
            "no credentials: send authorization: Bearer <token>",
        ))?;
        let token = header
            .strip_prefix("Bearer ")
            .ok_or(Denied::Unauthenticated(
                "the authorization is not of the form Bearer <token>",
            ))?
            .trim();
        let digest: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        // Every entry is compared, whatever matched, in constant time.
        let mut found = None;
        for (d, identity) in &self.tokens {
            if bool::from(d.ct_eq(&digest)) {
                found = Some(identity);
            }
        }
        found
            .map(Some)
            .ok_or(Denied::Unauthenticated("the token is not known"))
    }

    /// Whether the caller with `authorization` may do `action`.
    pub fn check(&self, authorization: Option<&str>, action: Action<'_>) -> Result<(), Denied> {
        match self.identify(authorization)? {
            None => Ok(()),
            Some(identity) => self.check_identity(identity, action),
        }
    }

    /// Whether `identity` may do `action`.
    pub fn check_identity(&self, identity: &Identity, action: Action<'_>) -> Result<(), Denied> {
        if identity.may(action) {
            return Ok(());
        }
        Err(Denied::Forbidden {
            name: identity.name.clone(),
            role: identity.role,
            what: describe(action),
        })
    }
}

fn describe(action: Action<'_>) -> String {
    match action {
        Action::Stream(id) => format!("send frames as robot {id:?}"),
        Action::ReadRobot(id) => format!("read robot {id:?}"),
        Action::ReadAll => "read every robot".to_owned(),
        Action::Reset => "reset a calibration".to_owned(),
    }
}

/// The hex SHA-256 digest of a token, as TOKENS.toml stores it.
pub fn token_digest(token: &str) -> String {
    hex::encode(Sha256::digest(token.trim().as_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    type TestResult = Result<(), Box<dyn std::error::Error>>;

    /// The test tokens, in a file of the test's own (`name`): the tests run at once.
    fn auth(name: &str) -> Result<Auth, Box<dyn std::error::Error>> {
        let dir = std::env::temp_dir().join(format!("stereonav-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(
            &path,
            format!(
                "[[token]]\nname = \"scout-1\"\nsha256 = \"{}\"\nrole = \"robot\"\nrobot_id = \"scout-1\"\n\n\
                 [[token]]\nname = \"ops\"\nsha256 = \"{}\"\nrole = \"operator\"\n\n\
                 [[token]]\nname = \"root\"\nsha256 = \"{}\"\nrole = \"admin\"\n",
                token_digest("robot-secret"),
                token_digest("ops-secret"),
                token_digest("admin-secret"),
            ),
        )?;
        Ok(Auth::from_tokens_file(&path)?)
    }

    #[test]
    fn roles_allow_what_the_contract_says() -> TestResult {
        let a = auth("roles")?;
        let robot = Some("Bearer robot-secret");
        let ops = Some("Bearer ops-secret");
        let admin = Some("Bearer admin-secret");
        assert_eq!(a.check(robot, Action::Stream("scout-1")), Ok(()));
        assert_eq!(a.check(robot, Action::ReadRobot("scout-1")), Ok(()));
        assert!(matches!(
            a.check(robot, Action::Stream("scout-2")),
            Err(Denied::Forbidden { .. })
        ));
        assert!(matches!(
            a.check(robot, Action::ReadAll),
            Err(Denied::Forbidden { .. })
        ));
        assert_eq!(a.check(ops, Action::ReadAll), Ok(()));
        assert_eq!(a.check(ops, Action::ReadRobot("scout-2")), Ok(()));
        assert!(matches!(
            a.check(ops, Action::Reset),
            Err(Denied::Forbidden { .. })
        ));
        assert!(matches!(
            a.check(ops, Action::Stream("scout-1")),
            Err(Denied::Forbidden { .. })
        ));
        assert_eq!(a.check(admin, Action::Reset), Ok(()));
        Ok(())
    }

    #[test]
    fn missing_or_unknown_tokens_are_unauthenticated() -> TestResult {
        let a = auth("missing")?;
        for header in [
            None,
            Some("Bearer nope"),
            Some("Basic abc"),
            Some("robot-secret"),
        ] {
            assert!(
                matches!(
                    a.check(header, Action::Stream("scout-1")),
                    Err(Denied::Unauthenticated(_))
                ),
                "{header:?}"
            );
        }
        // Without tokens everything is allowed.
        assert_eq!(Auth::open().check(None, Action::Reset), Ok(()));
        Ok(())
    }

    #[test]
    fn bad_token_files_name_what_is_wrong() -> TestResult {
        let dir = std::env::temp_dir().join(format!("stereonav-auth-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let path = dir.join("tokens.toml");
        std::fs::write(
            &path,
            "[[token]]\nname = \"x\"\nsha256 = \"abc\"\nrole = \"operator\"\n",
        )?;
        let e = Auth::from_tokens_file(&path).expect_err("short digest");
        assert!(e.to_string().contains("64 hex digits"), "{e}");
        std::fs::write(
            &path,
            format!(
                "[[token]]\nname = \"r\"\nsha256 = \"{}\"\nrole = \"robot\"\n",
                token_digest("t")
            ),
        )?;
        let e = Auth::from_tokens_file(&path).expect_err("no robot id");
        assert!(e.to_string().contains("needs robot_id"), "{e}");
        std::fs::write(&path, "[[token]]\nname = \"r\"\nrole = \"king\"\n")?;
        assert!(Auth::from_tokens_file(&path).is_err());
        Ok(())
    }
}
