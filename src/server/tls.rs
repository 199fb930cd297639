//! TLS for both listeners (`server.tls_cert` / `server.tls_key`, PEM): rustls on the ring
//! provider. REST gets a `TlsAcceptor` for its accept loop (HTTP/1.1 by ALPN); gRPC gets the
//! same identity through tonic's `ServerTlsConfig` (HTTP/2 by ALPN).

use std::path::Path;
use std::sync::Arc;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::TlsAcceptor;

use super::ServeError;
use crate::config::ServerConfig;

/// The server's identity, ready for both listeners.
#[derive(Clone)]
pub struct Tls {
    pub rest: TlsAcceptor,
    pub grpc: tonic::transport::ServerTlsConfig,
}

/// `None` when both keys are empty (plain TCP); an error naming the key when only one is set or
/// a file does not hold what it should.
pub fn load(cfg: &ServerConfig) -> Result<Option<Tls>, ServeError> {
    let (cert, key) = (cfg.tls_cert.as_path(), cfg.tls_key.as_path());
    match (cert.as_os_str().is_empty(), key.as_os_str().is_empty()) {
        (true, true) => return Ok(None),
        (false, true) => {
            return Err(tls_err(
                "server.tls_key is empty but server.tls_cert is set; set both or neither",
            ));
        }
        (true, false) => {
            return Err(tls_err(
                "server.tls_cert is empty but server.tls_key is set; set both or neither",
            ));
        }
        (false, false) => {}
    }
    let read = |p: &Path, key: &str| std::fs::read(p).map_err(|e| tls_err(format!("{key} `{}`: {e}", p.display())));
    let (cert_pem, key_pem) = (read(cert, "server.tls_cert")?, read(key, "server.tls_key")?);
    let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&cert_pem)
        .collect::<Result<_, _>>()
        .map_err(|e| tls_err(format!("server.tls_cert `{}`: {e}", cert.display())))?;
    if chain.is_empty() {
        return Err(tls_err(format!(
            "server.tls_cert `{}` holds no PEM certificate",
            cert.display()
        )));
    }
    let private = PrivateKeyDer::from_pem_slice(&key_pem)
        .map_err(|e| tls_err(format!("server.tls_key `{}`: no PEM private key ({e})", key.display())))?;
    // ring has no post-quantum key exchange (hence the deprecation); aws-lc-rs, which has, needs
    // cmake and a C toolchain to build, and ring is what tonic's and reqwest's TLS use here.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut rest = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| tls_err(e.to_string()))?
        .with_no_client_auth()
        .with_single_cert(chain, private)
        .map_err(|e| {
            tls_err(format!(
                "server.tls_cert and server.tls_key do not make an identity: {e}"
            ))
        })?;
    rest.alpn_protocols = vec![b"http/1.1".to_vec()];
    let identity = tonic::transport::Identity::from_pem(cert_pem, key_pem);
    Ok(Some(Tls {
        rest: TlsAcceptor::from(Arc::new(rest)),
        grpc: tonic::transport::ServerTlsConfig::new().identity(identity),
    }))
}

fn tls_err(msg: impl Into<String>) -> ServeError {
    ServeError::Tls(msg.into())
}
