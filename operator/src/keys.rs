//! Operator signing keys: `loggrip-operator keygen`, and loading the key a station signs with.
//!
//! An edge with an allow-list (`loggrip-edge run --operator-keys FILE`) executes only commands
//! signed by a listed operator's ed25519 key (docs/security.md). `keygen` makes a station's
//! key file (secret, mode 0600) and prints the line for the edges' allow-lists.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use loggrip_common::auth::{self, SigningIdentity};
use loggrip_common::protocol::{OperatorId, SessionEpoch};

use crate::commander::Commander;

/// Arguments of `loggrip-operator keygen`.
#[derive(Debug, clap::Args)]
pub struct KeygenArgs {
    /// The operator id the key signs as (what the station's `--operator` is).
    #[arg(long, env = "LOGGRIP_OPERATOR")]
    pub operator: OperatorId,

    /// Where to write the secret key (mode 0600). The allow-list line goes to `FILE.pub` and
    /// to standard output.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,

    /// Replace an existing key file (its old key stops working wherever it was listed).
    #[arg(long)]
    pub force: bool,
}

/// Writes a new key; returns the allow-list line.
pub fn keygen(args: &KeygenArgs) -> anyhow::Result<String> {
    let identity = SigningIdentity::generate(args.operator.clone())?;
    write_new(
        &args.out,
        identity.to_key_file().as_bytes(),
        0o600,
        args.force,
    )
    .with_context(|| format!("writing the key file {}", args.out.display()))?;
    let line = identity.allow_list_line();
    let public = public_path(&args.out);
    write_new(&public, format!("{line}\n").as_bytes(), 0o644, args.force)
        .with_context(|| format!("writing {}", public.display()))?;
    Ok(line)
}

fn public_path(key: &Path) -> PathBuf {
    let mut name = key.as_os_str().to_owned();
    name.push(".pub");
    PathBuf::from(name)
}

fn write_new(path: &Path, bytes: &[u8], mode: u32, force: bool) -> std::io::Result<()> {
    let mut options = std::fs::OpenOptions::new();
    options.write(true);
    if force {
        options.create(true).truncate(true);
    } else {
        options.create_new(true);
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt as _;
        options.mode(mode);
    }
    #[cfg(not(unix))]
    let _ = mode;
    let mut file = options.open(path)?;
    // `mode` applies only to a new file: a forced overwrite tightens an existing one too.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        file.set_permissions(std::fs::Permissions::from_mode(mode))?;
    }
    file.write_all(bytes)?;
    file.sync_all()
}

/// The commander of a station or of `send`: signing with `key` when one is given.
pub fn commander(
    operator: &OperatorId,
    key: Option<&Path>,
    epoch: SessionEpoch,
) -> anyhow::Result<Commander> {
    let commander = Commander::new(operator.clone(), epoch);
    match key {
        Some(path) => {
            let identity = auth::load_signing_key(path).context("reading --signing-key")?;
            tracing::info!(
                key = %auth::KeyFingerprint::of(&identity.public_key()),
                "commands are signed as {operator}"
            );
            Ok(commander.signing_with(identity)?)
        }
        None => Ok(commander),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keygen_writes_a_secret_key_the_station_can_load() {
        let dir = std::env::temp_dir().join(format!("loggrip-keygen-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("anna.key");
        let _ = std::fs::remove_file(&out);
        let _ = std::fs::remove_file(public_path(&out));
        let args = KeygenArgs {
            operator: "anna".parse().unwrap(),
            out: out.clone(),
            force: false,
        };
        let line = keygen(&args).unwrap();
        assert!(line.starts_with("anna "));
        let keys = auth::OperatorKeys::parse(&line, Path::new("-")).unwrap();
        let c = commander(&"anna".parse().unwrap(), Some(&out), SessionEpoch(1)).unwrap();
        assert!(c.signs());
        // Never overwritten by accident.
        assert!(keygen(&args).is_err());
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            let mode = std::fs::metadata(&out).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
            // Loosened permissions are refused with the fix in the message.
            std::fs::set_permissions(&out, std::fs::Permissions::from_mode(0o644)).unwrap();
            let err = commander(&"anna".parse().unwrap(), Some(&out), SessionEpoch(1)).unwrap_err();
            assert!(format!("{err:#}").contains("chmod 600"), "{err:#}");
        }
        // Another operator's key is refused.
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt as _;
            std::fs::set_permissions(&out, std::fs::Permissions::from_mode(0o600)).unwrap();
        }
        assert!(commander(&"bert".parse().unwrap(), Some(&out), SessionEpoch(1)).is_err());
        assert_eq!(keys.len(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
