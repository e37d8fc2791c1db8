//! The live monitor: a ratatui terminal UI when stdout is a terminal, plain status lines
//! (tracing, to stderr, once a second) otherwise.
//!
//! It reads [`Live`] (the live-status model, `crate::live`), which the recorder refreshes
//! ten times a second and the session controller updates on every episode change; it
//! never touches a ring or a driver.

use crate::live::{human_bytes, CommandTx, Live};
use crossterm::event::{self, Event as TermEvent, KeyCode, KeyEventKind, KeyModifiers};
use ratatui::layout::{Constraint, Direction, Layout};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Cell, Paragraph, Row, Sparkline, Table};
use schemas::control::{Command, SessionState};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Maps a key to a session command.
pub fn key_command(code: KeyCode, mods: KeyModifiers) -> Option<Command> {
    match code {
        KeyCode::Char('c') if mods.contains(KeyModifiers::CONTROL) => Some(Command::Quit),
        KeyCode::Char('s') | KeyCode::Char(' ') => Some(Command::Toggle),
        KeyCode::Char('d') => Some(Command::Discard),
        KeyCode::Char('y') => Some(Command::Success),
        KeyCode::Char('n') => Some(Command::Failure),
        KeyCode::Char('q') | KeyCode::Esc => Some(Command::Quit),
        _ => None,
    }
}

/// Runs the terminal UI until `done` is set; keys go to `cmds`. Restores the terminal
/// on the way out (also on error).
pub fn run_tui(
    live: Arc<Mutex<Live>>,
    cmds: CommandTx,
    done: Arc<std::sync::atomic::AtomicBool>,
) -> std::io::Result<()> {
    let mut terminal = ratatui::init();
    let r = tui_loop(&mut terminal, &live, &cmds, &done);
    ratatui::restore();
    r
}

fn tui_loop(
    terminal: &mut ratatui::DefaultTerminal,
    live: &Mutex<Live>,
    cmds: &CommandTx,
    done: &std::sync::atomic::AtomicBool,
) -> std::io::Result<()> {
    while !done.load(std::sync::atomic::Ordering::Relaxed) {
        let snap = live.lock().unwrap_or_else(|e| e.into_inner()).clone();
        terminal.draw(|f| draw(f, &snap))?;
        if event::poll(Duration::from_millis(100))? {
            if let TermEvent::Key(k) = event::read()? {
                if k.kind == KeyEventKind::Press {
                    if let Some(c) = key_command(k.code, k.modifiers) {
                        let _ = cmds.send((c, None));
                    }
                }
            }
        }
    }
    Ok(())
}

fn draw(f: &mut ratatui::Frame, l: &Live) {
    let area = f.area();
    let rows = Layout::default()
        .direction(Direction::Vertical)
        .constraints([
            Constraint::Length(3),
            Constraint::Min(6),
            Constraint::Length(7),
            Constraint::Length(3),
        ])
        .split(area);
    let (state_style, state) = match (l.state, l.episode) {
        (SessionState::Recording, Some(e)) => (
            Style::default()
                .fg(Color::White)
                .bg(Color::Red)
                .add_modifier(Modifier::BOLD),
            format!(" REC episode {e}  {:.1} s ", l.episode_since_s),
        ),
        (s, _) => (
            Style::default().fg(Color::Black).bg(Color::Green),
            format!(" {} ", s.as_str().to_uppercase()),
        ),
    };
    let head = Paragraph::new(Line::from(vec![
        Span::styled(state, state_style),
        Span::raw(format!(
            "  session {}  episodes {}  last: {}  written {:.1} MB  disk free {}",
            l.session,
            l.episodes_done,
            if l.last_label.is_empty() {
                "-"
            } else {
                &l.last_label
            },
            l.bytes_written as f64 / 1e6,
            l.disk_free.map_or("?".into(), human_bytes)
        )),
    ]))
    .block(
        Block::default()
            .borders(Borders::ALL)
            .title(" forceact daq "),
    );
    f.render_widget(head, rows[0]);

    let header = Row::new(
        [
            "stream",
            "rate / expected",
            "lost (rec+dev)",
            "rejected",
            "jitter p99",
            "latest",
        ]
        .into_iter()
        .map(|h| Cell::from(h).style(Style::default().add_modifier(Modifier::BOLD))),
    );
    let mut table_rows: Vec<Row> = l
        .streams
        .iter()
        .map(|s| {
            let ok = s.expected_hz == 0.0 || s.rate_hz >= 0.95 * s.expected_hz;
            let rate_style = if ok {
                Style::default().fg(Color::Green)
            } else {
                Style::default().fg(Color::Red)
            };
            Row::new(vec![
                Cell::from(s.name.clone()),
                Cell::from(if s.expected_hz > 0.0 {
                    format!("{:7.1} / {:.0} Hz", s.rate_hz, s.expected_hz)
                } else {
                    format!("{:7.1} Hz", s.rate_hz)
                })
                .style(rate_style),
                Cell::from(format!("{}+{}", s.recorder_lost, s.device_lost)),
                Cell::from(s.rejected.to_string()),
                Cell::from(format!("{:.0} µs", s.jitter_us[1])),
                Cell::from(s.latest.clone()),
            ])
        })
        .collect();
    for (name, fps) in &l.cameras {
        table_rows.push(Row::new(vec![
            Cell::from(name.clone()),
            Cell::from(format!("{fps:7.1} fps")),
        ]));
    }
    if l.cameras.is_empty() {
        table_rows.push(Row::new(vec![
            Cell::from("cameras"),
            Cell::from("not configured"),
        ]));
    }
    let table = Table::new(
        table_rows,
        [
            Constraint::Length(24),
            Constraint::Length(18),
            Constraint::Length(15),
            Constraint::Length(9),
            Constraint::Length(11),
            Constraint::Min(20),
        ],
    )
    .header(header)
    .block(Block::default().borders(Borders::ALL).title(" streams "));
    f.render_widget(table, rows[1]);

    let data: Vec<u64> = l.force.iter().map(|f| (f * 1000.0) as u64).collect();
    let now = l.force.back().copied().unwrap_or(0.0);
    let max = l.force.iter().copied().fold(0.0, f64::max);
    let spark = Sparkline::default()
        .block(
            Block::default()
                .borders(Borders::ALL)
                .title(format!(" |F| now {now:.3} N, max {max:.3} N (last 12 s) ")),
        )
        .data(&data)
        .style(Style::default().fg(Color::Yellow));
    f.render_widget(spark, rows[2]);

    let keys = if l.unattended {
        "unattended run  q quit".to_string()
    } else {
        "s start/stop  d discard  y success  n failure  q quit".to_string()
    };
    let foot = Paragraph::new(Line::from(vec![
        Span::styled(keys, Style::default().add_modifier(Modifier::BOLD)),
        Span::raw(format!("   {}", l.message)),
    ]))
    .block(
        Block::default()
            .borders(Borders::ALL)
            .title(format!(" {}  commands: {} ", l.session_dir, l.command_ring)),
    );
    f.render_widget(foot, rows[3]);
}
