//! `stance serve --tls-cert/--tls-key`: with a certificate generated here, a client that
//! trusts it is served over TLS; a plaintext client, or one that does not trust the
//! certificate, is refused; a missing key file stops the server before it listens.

mod common;

use std::process::{Command, Stdio};

use common::Server;
use stance_proto::v1 as pb;
use stance_proto::v1::stance_service_client::StanceServiceClient as StanceClient;
use tonic::transport::{Certificate, Channel, ClientTlsConfig};

/// A self-signed certificate for `localhost` and 127.0.0.1, written as PEM files in a
/// fresh directory: (directory, certificate path, key path, certificate PEM).
fn self_signed(tag: &str) -> (std::path::PathBuf, String, String, String) {
    let generated =
        rcgen::generate_simple_self_signed(vec!["localhost".to_string(), "127.0.0.1".to_string()])
            .expect("a certificate");
    let dir = std::env::temp_dir().join(format!("stance-tls-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    let pem = generated.cert.pem();
    std::fs::write(&cert, &pem).unwrap();
    std::fs::write(&key, generated.signing_key.serialize_pem()).unwrap();
    let path = |p: std::path::PathBuf| p.to_str().unwrap().to_string();
    (dir, path(cert), path(key), pem)
}

async fn list_robots(channel: Channel) -> Result<usize, tonic::Status> {
    let mut client = StanceClient::new(channel);
    let robots = client.list_robots(pb::ListRobotsRequest {}).await?;
    Ok(robots.into_inner().robots.len())
}

#[tokio::test]
async fn a_tls_server_serves_clients_that_trust_it_and_refuses_plaintext() {
    let (dir, cert, key, pem) = self_signed("serve");
    let server = Server::start(&["--tls-cert", &cert, "--tls-key", &key]);
    let port = server.addr.rsplit(':').next().unwrap().to_string();

    // A client trusting the certificate is served, by name and by address.
    for host in ["localhost", "127.0.0.1"] {
        let tls = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(&pem))
            .domain_name(host);
        let channel = Channel::from_shared(format!("https://{host}:{port}"))
            .unwrap()
            .tls_config(tls)
            .unwrap()
            .connect()
            .await
            .unwrap_or_else(|e| panic!("a TLS connection to {host}: {e:?}"));
        assert_eq!(list_robots(channel.clone()).await.unwrap(), 2);
        let mut client = StanceClient::new(channel);
        let created = client
            .create_batch(pb::CreateBatchRequest {
                robot: pb::Robot::Hopper as i32,
                num_envs: 2,
                ..Default::default()
            })
            .await
            .expect("a batch over TLS");
        assert!(created.into_inner().batch_id.starts_with("b-"));
    }

    // A plaintext client gets no answer: the server speaks only TLS.
    let plaintext = match Channel::from_shared(server.url()).unwrap().connect().await {
        Ok(channel) => list_robots(channel).await.err(),
        Err(e) => Some(tonic::Status::unavailable(e.to_string())),
    };
    assert!(plaintext.is_some(), "a plaintext client was served");

    // A TLS client that does not trust the certificate is refused too.
    let other_pem = rcgen::generate_simple_self_signed(vec!["localhost".to_string()])
        .unwrap()
        .cert
        .pem();
    let untrusting = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(&other_pem))
        .domain_name("localhost");
    let refused = match Channel::from_shared(format!("https://localhost:{port}"))
        .unwrap()
        .tls_config(untrusting)
        .unwrap()
        .connect()
        .await
    {
        Ok(channel) => list_robots(channel).await.err(),
        Err(e) => Some(tonic::Status::unavailable(e.to_string())),
    };
    assert!(
        refused.is_some(),
        "a client not trusting the certificate was served"
    );
    drop(server);
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_missing_key_stops_the_server_before_it_listens() {
    let (dir, cert, _, _) = self_signed("missing");
    let missing = dir.join("no-such-key.pem");
    let output = Command::new(env!("CARGO_BIN_EXE_stance"))
        .args([
            "serve",
            "--addr",
            "127.0.0.1:0",
            "--tls-cert",
            &cert,
            "--tls-key",
        ])
        .arg(&missing)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(!output.status.success());
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!stdout.contains("listening"), "{stdout}");
    assert!(stderr.contains("--tls-key"), "{stderr}");
    // --tls-cert alone is refused by the flag parser.
    let alone = Command::new(env!("CARGO_BIN_EXE_stance"))
        .args(["serve", "--addr", "127.0.0.1:0", "--tls-cert", &cert])
        .output()
        .unwrap();
    assert!(!alone.status.success());
    let _ = std::fs::remove_dir_all(dir);
}
