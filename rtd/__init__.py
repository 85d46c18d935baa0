"""The RT daemon's service side around the 1 kHz cycle of `rt_core`: the daemon itself (`daemon`), its
configuration (`config`), the command server and access control (`server`, `security`, `connguard`),
the telemetry publisher (`publisher`), the task builder process (`taskbuild`) and what the status
says and the fix it names (`guidance`). It owns ZeroMQ, msgpack, files and threads; the cycle owns
none of them.
"""
