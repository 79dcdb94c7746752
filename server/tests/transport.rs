//! Transport limits against a real server: running out of file handles, oversized
//! messages, and request bodies that stall.

mod common;

use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::*;
use stance_proto::v1 as pb;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

/// Waits (up to 10 s) until the server answers a health check on a new connection.
async fn healthy_again(server: &Server) {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let attempt = async {
            let channel = tonic::transport::Channel::from_shared(server.url())
                .unwrap()
                .connect()
                .await
                .ok()?;
            HealthClient::new(channel)
                .check(HealthCheckRequest::default())
                .await
                .ok()
        };
        if let Ok(Some(_)) = tokio::time::timeout(Duration::from_secs(2), attempt).await {
            return;
        }
        assert!(Instant::now() < deadline, "the server did not recover");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn out_of_file_handles_the_accept_loop_backs_off_and_recovers() {
    const FDS: u32 = 64;
    let server = Server::start_with_fd_limit(FDS, &[]);
    // Far more connections than the server has handles for: it accepts until EMFILE, the
    // rest wait in the listen backlog, and the listener stays readable.
    let flood: Vec<TcpStream> = (0..150)
        .map(|_| TcpStream::connect(&server.addr).expect("the backlog takes it"))
        .collect();
    let deadline = Instant::now() + Duration::from_secs(10);
    while server.open_fds() < FDS as usize {
        assert!(
            Instant::now() < deadline,
            "the server never ran out of file handles ({} open)",
            server.open_fds()
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let before = server.cpu_ticks();
    let flood_time = Duration::from_secs(2);
    tokio::time::sleep(flood_time).await;
    let used = server.cpu_ticks() - before;
    println!(
        "EMFILE flood: {} connections on {FDS} handles; server CPU {} ms over {} ms",
        flood.len(),
        used * 10,
        flood_time.as_millis()
    );
    // An accept loop that retried at once would spin a core: ~2 s of CPU in 2 s.
    assert!(
        used * 10 < 250,
        "the server used {} ms of CPU in a {} ms flood",
        used * 10,
        flood_time.as_millis()
    );
    drop(flood);
    healthy_again(&server).await;
    let mut client = server.client().await;
    let id = ready(&mut client, hoppers(1, 0, pb::AutoresetMode::SameStep)).await;
    step(&mut client, &id, [1, 2], &[0.0, 0.0])
        .await
        .expect("steps after the flood");
}
