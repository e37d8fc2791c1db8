#!/usr/bin/env python3
"""Clients for the CPU measurement: drains everything a recorder would read.

Binds UDP 48051/48052 (streamer telemetry), streams RDT from 127.0.0.1:49152 and reads
both MJPEG eyes from 127.0.0.1:8090 for DURATION seconds, then prints what it got.
"""
import socket, sys, threading, time

DUR = float(sys.argv[1]) if len(sys.argv) > 1 else 20.0
stop = time.time() + DUR
counts = {}

def udp_sink(name, port=None, rdt=None):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port or 0))
    s.settimeout(0.5)
    if rdt:
        s.sendto(bytes([0x12, 0x34, 0, 2, 0, 0, 0, 0]), rdt)
    n = 0
    while time.time() < stop:
        try:
            d = s.recv(65536)
            n += len(d) // 36 if rdt else 1
        except socket.timeout:
            pass
    if rdt:
        s.sendto(bytes([0x12, 0x34, 0, 0, 0, 0, 0, 0]), rdt)
    counts[name] = n

def mjpeg(path):
    s = socket.create_connection(("127.0.0.1", 8090))
    s.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
    s.settimeout(1.0)
    n = 0
    buf = b""
    while time.time() < stop:
        try:
            d = s.recv(1 << 16)
        except socket.timeout:
            continue
        if not d:
            break
        buf += d
        n += buf.count(b"--frame\r\n")
        buf = buf[-16:]
    counts[path] = n

ts = [
    threading.Thread(target=udp_sink, args=("psm1", 48051)),
    threading.Thread(target=udp_sink, args=("psm2", 48052)),
    threading.Thread(target=udp_sink, args=("rdt_records", None, ("127.0.0.1", 49152))),
    threading.Thread(target=mjpeg, args=("/left",)),
    threading.Thread(target=mjpeg, args=("/right",)),
]
for t in ts:
    t.start()
for t in ts:
    t.join()
print({k: (v, round(v / DUR, 1)) for k, v in counts.items()})
