//! A minimal HTTP/1.1 client over one keep-alive TCP connection, for the benchmark and the
//! live tests (no HTTP client crate in the dependency tree).
//!
//! It sends `GET` requests with optional extra headers and reads responses framed by
//! `Content-Length` (which is how the server frames every response); anything else is an
//! error. Not a general-purpose client.

use std::net::SocketAddr;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Errors of [`HttpClient`].
#[derive(Debug, thiserror::Error)]
pub enum HttpClientError {
    /// Connecting, writing or reading failed.
    #[error("HTTP I/O: {0}")]
    Io(#[from] std::io::Error),
    /// The response is not what this client can read.
    #[error("malformed HTTP response: {0}")]
    Malformed(String),
}

/// A response: status, headers (names lower-cased), body.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HttpResponse {
    /// Status code.
    pub status: u16,
    /// Header names (lower case) and values, in order.
    pub headers: Vec<(String, String)>,
    /// The body.
    pub body: Vec<u8>,
}

impl HttpResponse {
    /// The first header named `name` (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&str> {
        let name = name.to_ascii_lowercase();
        self.headers.iter().find(|(n, _)| *n == name).map(|(_, v)| v.as_str())
    }

    /// The body parsed as JSON.
    pub fn json(&self) -> Result<serde_json::Value, HttpClientError> {
        serde_json::from_slice(&self.body)
            .map_err(|e| HttpClientError::Malformed(format!("body is not JSON: {e}")))
    }
}

/// One keep-alive connection to `addr`.
pub struct HttpClient {
    addr: SocketAddr,
    stream: TcpStream,
    buffer: Vec<u8>,
}

impl HttpClient {
    /// Connects to `addr`.
    pub async fn connect(addr: SocketAddr) -> Result<Self, HttpClientError> {
        let stream = TcpStream::connect(addr).await?;
        stream.set_nodelay(true)?;
        Ok(Self { addr, stream, buffer: Vec::with_capacity(64 * 1024) })
    }

    /// `GET path` with `headers`.
    pub async fn get(
        &mut self,
        path: &str,
        headers: &[(&str, &str)],
    ) -> Result<HttpResponse, HttpClientError> {
        let mut request = format!("GET {path} HTTP/1.1\r\nHost: {}\r\n", self.addr);
        for (name, value) in headers {
            request.push_str(&format!("{name}: {value}\r\n"));
        }
        request.push_str("\r\n");
        self.stream.write_all(request.as_bytes()).await?;
        self.read_response().await
    }

    async fn read_response(&mut self) -> Result<HttpResponse, HttpClientError> {
        let head_end = loop {
            if let Some(i) = find(&self.buffer, b"\r\n\r\n") {
                break i;
            }
            self.fill().await?;
        };
        let head = std::str::from_utf8(&self.buffer[..head_end])
            .map_err(|_| HttpClientError::Malformed("non-UTF-8 header".into()))?;
        let mut lines = head.split("\r\n");
        let status_line = lines.next().unwrap_or_default();
        let status = status_line
            .split(' ')
            .nth(1)
            .and_then(|s| s.parse::<u16>().ok())
            .ok_or_else(|| HttpClientError::Malformed(format!("status line {status_line:?}")))?;
        let mut headers = Vec::new();
        for line in lines {
            let (name, value) = line
                .split_once(':')
                .ok_or_else(|| HttpClientError::Malformed(format!("header line {line:?}")))?;
            headers.push((name.trim().to_ascii_lowercase(), value.trim().to_owned()));
        }
        let length = match headers.iter().find(|(n, _)| n == "content-length") {
            Some((_, v)) => {
                v.parse::<usize>().map_err(|_| HttpClientError::Malformed(format!("content-length {v:?}")))?
            }
            None if status == 304 || status == 204 => 0,
            None => return Err(HttpClientError::Malformed("no content-length".into())),
        };
        let body_start = head_end + 4;
        while self.buffer.len() < body_start + length {
            self.fill().await?;
        }
        let body = self.buffer[body_start..body_start + length].to_vec();
        self.buffer.drain(..body_start + length);
        Ok(HttpResponse { status, headers, body })
    }

    async fn fill(&mut self) -> Result<(), HttpClientError> {
        let mut chunk = [0u8; 16 * 1024];
        let n = self.stream.read(&mut chunk).await?;
        if n == 0 {
            return Err(HttpClientError::Malformed("connection closed mid-response".into()));
        }
        self.buffer.extend_from_slice(&chunk[..n]);
        Ok(())
    }
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}
