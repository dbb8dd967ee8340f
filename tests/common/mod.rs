//! Shared test harness: the real server on 127.0.0.1:0 and a connected
//! generated client.
#![allow(dead_code)]

use alc::proto::{self, active_loop_closure_client::ActiveLoopClosureClient, compute_target_response::Outcome};
use std::net::SocketAddr;
use tokio::sync::oneshot;
use tonic::transport::Channel;

/// A server running in this process, stopped when dropped.
pub struct TestServer {
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl TestServer {
    pub async fn start() -> Self {
        let (listener, addr) = alc::server::bind("127.0.0.1:0".parse().unwrap()).await.expect("bind");
        let (tx, rx) = oneshot::channel();
        let task = tokio::spawn(async move {
            alc::server::serve(listener, async {
                let _ = rx.await;
            })
            .await
            .expect("server");
        });
        Self { addr, stop: Some(tx), task: Some(task) }
    }

    pub async fn channel(&self) -> Channel {
        Channel::from_shared(format!("http://{}", self.addr)).unwrap().connect().await.expect("connect")
    }

    pub async fn client(&self) -> ActiveLoopClosureClient<Channel> {
        ActiveLoopClosureClient::new(self.channel().await)
            .max_decoding_message_size(alc::server::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(alc::server::MAX_MESSAGE_BYTES)
    }

    /// Stops the server and waits until it has exited.
    pub async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.task.take().unwrap().await.expect("server task");
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }
}

/// The response's target; panics with the reason when there is none.
pub fn target(r: &proto::ComputeTargetResponse) -> &proto::Candidate {
    match r.outcome.as_ref().expect("outcome") {
        Outcome::Target(t) => t,
        Outcome::NoTargetReason(reason) => panic!("no target: {:?}", proto::NoTargetReason::try_from(*reason)),
    }
}

/// The request with every planar keyframe turned into the same pose in 3D
/// (a yaw-only quaternion) at height `z`.
pub fn to_spatial(mut r: proto::ComputeTargetRequest, z: f64) -> proto::ComputeTargetRequest {
    for kf in &mut r.graph.as_mut().unwrap().keyframes {
        let Some(proto::keyframe::Pose::Planar(p)) = kf.pose else { panic!("expected planar keyframes") };
        let (s, c) = (p.yaw / 2.0).sin_cos();
        kf.pose = Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
            position: Some(proto::Vector3 { x: p.x, y: p.y, z }),
            orientation: Some(proto::Quaternion { x: 0.0, y: 0.0, z: s, w: c }),
        }));
    }
    r
}
