"""The simulator link of the PX4 stand-ins (hover_peer.py, px4_inner_peer.py): the bridge's TCP
server, as PX4's simulator_mavlink connects to it, or a flight controller on USB serial, the
far end of a pseudo-terminal whose slave the bridge opens as its serial port.

connect(WHERE): WHERE is a TCP port, or pty:PATH. With pty:PATH the stand-in opens a
pseudo-terminal pair, keeps the master side and links PATH to the slave device (as udev links
/dev/serial/by-id/... to a board's ttyACM device); close() unplugs the board (the device and
the link gone), reopen() plugs it in again 0.2 s later, as a new device behind the same PATH.
"""
import errno
import os
import socket
import time
import tty


class TcpLink:
    """The bridge's TCP server."""

    def __init__(self, port):
        self.port = port
        self.sock = self._connect()

    def _connect(self):
        for _ in range(500):
            try:
                s = socket.create_connection(("127.0.0.1", self.port), timeout=60)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                return s
            except OSError:
                time.sleep(0.02)
        raise SystemExit("cannot connect to 127.0.0.1:%d" % self.port)

    def recv(self):
        """Bytes read, or b"" when the bridge closed the link."""
        try:
            return self.sock.recv(65536)
        except OSError:
            return b""

    def send(self, data):
        self.sock.sendall(data)

    def close(self):
        self.sock.close()

    def reopen(self):
        self.sock = self._connect()


class PtyLink:
    """A board on USB serial: the master side of a pseudo-terminal, PATH linked to its slave."""

    def __init__(self, path):
        self.path = path
        self._plug()

    def _plug(self):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        # the link replaced in one step, as udev does for a board plugged in again
        tmp = self.path + ".new"
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.path)
        # only the bridge holds the slave: when it closes the port, reads here fail
        os.close(slave)
        self.heard = False

    def recv(self):
        """Bytes read, or b"" when the bridge closed the port (after it first spoke)."""
        deadline = time.monotonic() + 60
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError as e:
                if e.errno != errno.EIO:
                    raise
                # EIO: no slave open, i.e. the bridge has not opened the port yet, or has
                # closed it
                if self.heard or time.monotonic() > deadline:
                    return b""
                time.sleep(0.01)
                continue
            self.heard = self.heard or bool(data)
            return data

    def send(self, data):
        while data:
            data = data[os.write(self.master, data):]

    def close(self):
        os.close(self.master)
        os.unlink(self.path)

    def reopen(self):
        time.sleep(0.2)
        self._plug()


def connect(where):
    """The link WHERE names: a TCP port, or pty:PATH."""
    if where.startswith("pty:"):
        return PtyLink(where[len("pty:"):])
    return TcpLink(int(where))
