//! The worker's side of the HTTP protocol: one method per endpoint, errors classified.

use std::path::Path;
use std::time::Duration;

use futures_util::StreamExt;
use reqwest::StatusCode;
use serde::Serialize;
use serde::de::DeserializeOwned;
use shearflow_protocol::{
    Accepted, ArtifactView, AttemptStarted, CONTENT_HASH_HEADER, CompleteRequest, FailRequest,
    Heartbeat, HeartbeatReply, LEASE_TOKEN_HEADER, LeaseGrant, LeaseRefusal, LeaseRequest,
    ProblemDetails, ProgressBatch,
};
use tokio::io::AsyncWriteExt;

use crate::WorkerError;

/// Time allowed for one request other than the lease long-poll.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// The answer to a lease request that granted a run.
#[derive(Debug, Clone, PartialEq)]
pub enum Leased {
    /// A grant this worker reads whole.
    Grant(Box<LeaseGrant>),
    /// A grant whose lease this worker can name (run and token) but whose rest it cannot read:
    /// a newer server's resolved case with a field this worker predates (a feature it would
    /// not run), or another part of the grant it cannot parse. The worker refuses it
    /// (`POST .../refuse`), so that the run goes back to the queue at once without a lost
    /// lease and is not offered to this worker again.
    Unreadable {
        /// The run.
        run_id: i64,
        /// The lease token, for the refusal.
        lease_token: String,
        /// What could not be read, with the JSON pointer into the case where that is where.
        reason: String,
    },
}

/// The part of a grant every version of the protocol has: enough to refuse it.
#[derive(serde::Deserialize)]
struct GrantHead {
    run_id: i64,
    lease_token: String,
    case: serde_json::Value,
}

/// Reads the body of a lease grant: the whole [`LeaseGrant`], or [`Leased::Unreadable`] when
/// only its run and token can be read; an error when not even those can.
pub fn read_grant(body: &[u8]) -> Result<Leased, WorkerError> {
    let whole = match serde_json::from_slice::<LeaseGrant>(body) {
        Ok(grant) => return Ok(Leased::Grant(Box::new(grant))),
        Err(e) => e,
    };
    let head: GrantHead = serde_json::from_slice(body).map_err(|_| WorkerError::Refused {
        status: 200,
        detail: format!("the lease grant is unreadable: {whole}"),
    })?;
    let what = match shearflow_api::ResolvedCase::from_json_str(&head.case.to_string()) {
        Err(e) => format!("its resolved case: {e}"),
        Ok(_) => format!("the grant: {whole}"),
    };
    let mut reason = format!(
        "this worker (shearflow {}) cannot read {what}; a newer worker can run it",
        env!("CARGO_PKG_VERSION")
    );
    if reason.len() > MAX_REFUSAL {
        let mut end = MAX_REFUSAL - 3;
        while !reason.is_char_boundary(end) {
            end -= 1;
        }
        reason.truncate(end);
        reason.push_str("...");
    }
    Ok(Leased::Unreadable {
        run_id: head.run_id,
        lease_token: head.lease_token,
        reason,
    })
}

/// The longest refusal message the server takes (bytes).
const MAX_REFUSAL: usize = 1000;

/// A client of one server.
#[derive(Debug, Clone)]
pub struct Api {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
}

impl Api {
    /// A client of the server at `base` (`http://host:port`), with an optional bearer token.
    pub fn new(base: &str, token: Option<String>) -> Result<Self, WorkerError> {
        let http = reqwest::Client::builder()
            .connect_timeout(Duration::from_secs(10))
            .build()
            .map_err(WorkerError::Transport)?;
        Ok(Self {
            http,
            base: base.trim_end_matches('/').to_owned(),
            token,
        })
    }

    fn request(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let mut req = self
            .http
            .request(method, format!("{}{path}", self.base))
            .timeout(REQUEST_TIMEOUT);
        if let Some(token) = &self.token {
            req = req.bearer_auth(token);
        }
        req
    }

    async fn send<T: DeserializeOwned>(req: reqwest::RequestBuilder) -> Result<T, WorkerError> {
        let response = req.send().await.map_err(WorkerError::Transport)?;
        let status = response.status();
        if status.is_success() {
            return response.json().await.map_err(WorkerError::Transport);
        }
        Err(Self::refusal(status, response).await)
    }

    async fn refusal(status: StatusCode, response: reqwest::Response) -> WorkerError {
        let problem = response.json::<ProblemDetails>().await.ok();
        match status {
            StatusCode::CONFLICT => WorkerError::StaleLease,
            StatusCode::NOT_FOUND => WorkerError::StaleLease,
            _ => WorkerError::Refused {
                status: status.as_u16(),
                detail: problem.map_or_else(|| status.to_string(), |p| p.detail),
            },
        }
    }

    fn write<B: Serialize>(
        &self,
        run_id: i64,
        what: &str,
        token: &str,
        body: &B,
    ) -> reqwest::RequestBuilder {
        self.request(
            reqwest::Method::POST,
            &format!("/v1/worker/runs/{run_id}/{what}"),
        )
        .header(LEASE_TOKEN_HEADER, token)
        .json(body)
    }

    /// Asks for a run, waiting up to `wait` for one; `None` when none was queued.
    pub async fn lease(
        &self,
        req: &LeaseRequest,
        wait: Duration,
    ) -> Result<Option<Leased>, WorkerError> {
        let response = self
            .request(reqwest::Method::POST, "/v1/worker/lease")
            .timeout(wait + REQUEST_TIMEOUT)
            .json(req)
            .send()
            .await
            .map_err(WorkerError::Transport)?;
        match response.status() {
            StatusCode::NO_CONTENT => Ok(None),
            s if s.is_success() => {
                let body = response.bytes().await.map_err(WorkerError::Transport)?;
                read_grant(&body).map(Some)
            }
            s => Err(Self::refusal(s, response).await),
        }
    }

    /// Renews the lease.
    pub async fn heartbeat(
        &self,
        run_id: i64,
        token: &str,
        beat: &Heartbeat,
    ) -> Result<HeartbeatReply, WorkerError> {
        Self::send(self.write(run_id, "heartbeat", token, beat)).await
    }

    /// Posts progress samples.
    pub async fn progress(
        &self,
        run_id: i64,
        token: &str,
        batch: &ProgressBatch,
    ) -> Result<Accepted, WorkerError> {
        Self::send(self.write(run_id, "progress", token, batch)).await
    }

    /// Uploads the file at `path` as artifact `name`, with its BLAKE3 hash.
    pub async fn upload(
        &self,
        run_id: i64,
        token: &str,
        name: &str,
        path: &Path,
    ) -> Result<ArtifactView, WorkerError> {
        self.put_file(
            &format!("/v1/worker/runs/{run_id}/artifacts/{name}"),
            token,
            path,
        )
        .await
    }

    /// Uploads the checkpoint file at `path` as `name`, holding `step` and time `t`.
    pub async fn upload_checkpoint(
        &self,
        run_id: i64,
        token: &str,
        name: &str,
        step: u64,
        t: f64,
        path: &Path,
    ) -> Result<ArtifactView, WorkerError> {
        self.put_file(
            &format!("/v1/worker/runs/{run_id}/checkpoints/{name}?step={step}&t={t:?}"),
            token,
            path,
        )
        .await
    }

    /// Downloads checkpoint `name` into `dest`; returns the `blake3:` hash of the bytes
    /// received.
    pub async fn download_checkpoint(
        &self,
        run_id: i64,
        token: &str,
        name: &str,
        dest: &Path,
    ) -> Result<String, WorkerError> {
        let response = self
            .request(
                reqwest::Method::GET,
                &format!("/v1/worker/runs/{run_id}/checkpoints/{name}"),
            )
            .timeout(Duration::from_secs(600))
            .header(LEASE_TOKEN_HEADER, token)
            .send()
            .await
            .map_err(WorkerError::Transport)?;
        let status = response.status();
        if status == StatusCode::NOT_FOUND {
            // The checkpoint is gone (pruned), not the lease: the caller tries the next.
            let problem = response.json::<ProblemDetails>().await.ok();
            return Err(WorkerError::Refused {
                status: 404,
                detail: problem.map_or_else(|| status.to_string(), |p| p.detail),
            });
        }
        if !status.is_success() {
            return Err(Self::refusal(status, response).await);
        }
        let io = |source| WorkerError::Io {
            context: format!("writing {}", dest.display()),
            source,
        };
        let mut file = tokio::fs::File::create(dest).await.map_err(io)?;
        let mut hasher = blake3::Hasher::new();
        let mut body = response.bytes_stream();
        while let Some(chunk) = body.next().await {
            let chunk = chunk.map_err(WorkerError::Transport)?;
            hasher.update(&chunk);
            file.write_all(&chunk).await.map_err(io)?;
        }
        file.flush().await.map_err(io)?;
        Ok(format!("blake3:{}", hasher.finalize().to_hex()))
    }

    /// Says what the attempt starts from.
    pub async fn started(
        &self,
        run_id: i64,
        token: &str,
        req: &AttemptStarted,
    ) -> Result<Accepted, WorkerError> {
        Self::send(self.write(run_id, "started", token, req)).await
    }

    async fn put_file(
        &self,
        url_path: &str,
        token: &str,
        path: &Path,
    ) -> Result<ArtifactView, WorkerError> {
        let data = tokio::fs::read(path)
            .await
            .map_err(|source| WorkerError::Io {
                context: format!("reading {}", path.display()),
                source,
            })?;
        let hash = format!("blake3:{}", blake3::hash(&data).to_hex());
        let req = self
            .request(reqwest::Method::PUT, url_path)
            .header(LEASE_TOKEN_HEADER, token)
            .header(CONTENT_HASH_HEADER, hash)
            .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
            .body(data);
        Self::send(req).await
    }

    /// Reports how the solver's run ended.
    pub async fn complete(
        &self,
        run_id: i64,
        token: &str,
        req: &CompleteRequest,
    ) -> Result<Accepted, WorkerError> {
        Self::send(self.write(run_id, "complete", token, req)).await
    }

    /// Gives the run up for good.
    pub async fn fail(
        &self,
        run_id: i64,
        token: &str,
        req: &FailRequest,
    ) -> Result<Accepted, WorkerError> {
        Self::send(self.write(run_id, "fail", token, req)).await
    }

    /// Gives back a lease this worker cannot hold: the run goes back to the queue and is not
    /// leased to this worker again.
    pub async fn refuse(
        &self,
        run_id: i64,
        token: &str,
        req: &LeaseRefusal,
    ) -> Result<Accepted, WorkerError> {
        Self::send(self.write(run_id, "refuse", token, req)).await
    }

    /// Puts the run back in the queue.
    pub async fn release(&self, run_id: i64, token: &str) -> Result<Accepted, WorkerError> {
        let req = self
            .request(
                reqwest::Method::POST,
                &format!("/v1/worker/runs/{run_id}/release"),
            )
            .header(LEASE_TOKEN_HEADER, token);
        Self::send(req).await
    }
}
