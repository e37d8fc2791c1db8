//! The session control protocol of `daq record`, shared by daq (which serves it on
//! `<session dir>/control.sock` and stdin) and its clients (`policy rollout`, scripts).
//!
//! One request per line, one reply line per request, in either of two forms:
//! - **words**, for a foot pedal or a person: `start`, `stop`, `toggle`, `discard`,
//!   `success` (`y`), `failure` (`n`), `status`, `quit` (`q`); the reply is text,
//!   `ok ...` or `error: ...`, and for `status` the [`Status`] object as JSON;
//! - **JSON**, for programs: a line starting with `{`, `{"cmd":"start"}`; the reply is a
//!   [`Reply`] as one JSON line, so a client reads fields instead of matching text.

use crate::recording::Label;
use crate::sim_api::Outcome;
use serde::{Deserialize, Serialize};

/// A session command (from a key, a socket line, stdin, or the schedule).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Command {
    Start,
    Stop,
    Toggle,
    Discard,
    Success,
    Failure,
    Status,
    Quit,
}

impl Command {
    /// The command a protocol word names.
    pub fn from_word(word: &str) -> Option<Command> {
        Some(match word {
            "start" => Command::Start,
            "stop" => Command::Stop,
            "toggle" => Command::Toggle,
            "discard" => Command::Discard,
            "success" | "y" => Command::Success,
            "failure" | "n" => Command::Failure,
            "status" => Command::Status,
            "quit" | "q" => Command::Quit,
            _ => return None,
        })
    }
}

/// A JSON request line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Request {
    pub cmd: Command,
}

/// One request line, parsed: the command and whether the reply is JSON.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParsedLine {
    pub cmd: Command,
    pub json: bool,
}

/// Parses one protocol line (words or JSON). The error is the text to reply.
pub fn parse_line(line: &str) -> Result<ParsedLine, String> {
    let line = line.trim();
    if line.starts_with('{') {
        return serde_json::from_str::<Request>(line)
            .map(|r| ParsedLine {
                cmd: r.cmd,
                json: true,
            })
            .map_err(|e| {
                format!(
                    "error: bad request {line:?}: {e}; send {{\"cmd\":\"start\"}} (start, stop, \
                     toggle, discard, success, failure, status, quit)"
                )
            });
    }
    Command::from_word(line)
        .map(|cmd| ParsedLine { cmd, json: false })
        .ok_or_else(|| {
            format!(
                "error: unknown command {line:?}; one of start, stop, toggle, discard, \
                 success, failure, status, quit"
            )
        })
}

/// What the session is doing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SessionState {
    #[default]
    Idle,
    Recording,
    /// Stopped; the recorder is closing the episode's file.
    Closing,
}

impl SessionState {
    pub fn as_str(self) -> &'static str {
        match self {
            SessionState::Idle => "idle",
            SessionState::Recording => "recording",
            SessionState::Closing => "closing",
        }
    }
}

/// One stream in a [`Status`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StreamStatus {
    pub name: String,
    pub rate_hz: f64,
    pub expected_hz: f64,
    pub recorder_lost: u64,
    pub device_lost: u64,
    pub rejected: u64,
}

/// The reply to `status`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub state: SessionState,
    pub episode: Option<u32>,
    pub elapsed_s: f64,
    /// Episodes recorded so far.
    pub episodes: usize,
    pub bytes_written: u64,
    pub disk_free: Option<u64>,
    pub streams: Vec<StreamStatus>,
}

/// The reply to any request.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Reply {
    /// The request was carried out.
    pub ok: bool,
    /// What happened, for a person (`started episode 3 -> s_ep0003.mcap`, or the error).
    pub message: String,
    /// The episode the request concerned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode: Option<u32>,
    /// Its file name in the session folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// The label it now carries.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<Label>,
    /// The simulated rig's judge at `stop`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub outcome: Option<Outcome>,
    /// The answer to `status`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub status: Option<Status>,
}

impl Reply {
    pub fn ok(message: impl Into<String>) -> Reply {
        Reply {
            ok: true,
            message: message.into(),
            ..Default::default()
        }
    }

    pub fn error(message: impl Into<String>) -> Reply {
        Reply {
            ok: false,
            message: message.into(),
            ..Default::default()
        }
    }

    pub fn episode(mut self, episode: u32) -> Reply {
        self.episode = Some(episode);
        self
    }

    /// The word-protocol reply line: `ok <message>`, `error: <message>`, or the status
    /// object as JSON.
    pub fn text(&self) -> String {
        match (&self.status, self.ok) {
            (Some(s), true) => serde_json::to_string(s).unwrap_or_default(),
            (_, true) => format!("ok {}", self.message),
            (_, false) => format!("error: {}", self.message),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_and_json_parse_to_the_same_command() {
        assert_eq!(
            parse_line("start\n"),
            Ok(ParsedLine {
                cmd: Command::Start,
                json: false
            })
        );
        assert_eq!(parse_line(" q ").map(|p| p.cmd), Ok(Command::Quit));
        assert_eq!(
            parse_line(r#"{"cmd":"stop"}"#),
            Ok(ParsedLine {
                cmd: Command::Stop,
                json: true
            })
        );
        assert!(parse_line("begin").unwrap_err().contains("one of start"));
        assert!(parse_line(r#"{"cmd":"begin"}"#)
            .unwrap_err()
            .starts_with("error: bad request"));
        assert!(parse_line(r#"{"cmd":"stop","x":1}"#).is_err());
    }

    #[test]
    fn replies_read_as_text_and_as_json() {
        let r = Reply::ok("stopped episode 2").episode(2);
        assert_eq!(r.text(), "ok stopped episode 2");
        let j = serde_json::to_string(&r).unwrap();
        assert_eq!(
            j,
            r#"{"ok":true,"message":"stopped episode 2","episode":2}"#
        );
        assert_eq!(serde_json::from_str::<Reply>(&j).unwrap(), r);
        assert_eq!(
            Reply::error("no episode is running").text(),
            "error: no episode is running"
        );
        let s = Reply {
            status: Some(Status::default()),
            ..Reply::ok("")
        };
        assert!(s.text().starts_with(r#"{"state":"idle""#), "{}", s.text());
    }
}
