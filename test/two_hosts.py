"""Two hosts on this machine: two network namespaces joined by a veth pair, made without root.

For the tests that run the node graph split across hosts. One user namespace (``unshare
--user --map-root-user --net``) owns both network namespaces: the first host's is created
with it, the second inside it (``unshare --net``), so a user without root has
``CAP_NET_ADMIN`` over both and can move one end of a veth pair into the other. Each host has
only its loopback and its end of the pair, addressed in a private /24 that exists nowhere
else (nothing is routed out: the namespaces have no other interface), plus a route for
multicast (224.0.0.0/4) over the pair, which DDS's automatic discovery needs (without it,
sending to the discovery group fails and no participant is found).

A process is put on a host by prefixing its command with :meth:`TwoHosts.command_prefix`
(``nsenter`` into the namespaces of the process that holds them; ``nsenter`` executes the
command itself, so the process started is the command and a signal sent to it reaches it).
The holders are ``sh`` reading their standard input: closing it ends them, and a test that
dies ends them too, since its end of the pipe closes.

``TwoHosts.interface_bytes`` reads a host's veth counters from ``/proc/<pid>/net/dev`` (the
network namespace's own view), which shows what crossed the pair: loopback traffic inside a
host and shared memory between processes do not count there.
"""

import os
import shutil
import subprocess
import time
from pathlib import Path

#: The hosts' names, in the order they are made.
HOSTS = ('cameras', 'compute')
#: Each host's veth end and address (in 10.213.7.0/24: private, and only inside the pair).
INTERFACES = {'cameras': 'smveth-cam', 'compute': 'smveth-cmp'}
ADDRESSES = {'cameras': '10.213.7.1', 'compute': '10.213.7.2'}
PREFIX_LENGTH = 24
_SETUP_TIMEOUT_S = 10.0


class NamespacesUnavailableError(RuntimeError):
    """This environment cannot make the namespaces (a tool is missing or unshare is refused)."""


def _net_namespace(pid: int) -> str:
    return str(Path(f'/proc/{pid}/ns/net').readlink())


class TwoHosts:
    """Two network namespaces, ``cameras`` and ``compute``, joined by a veth pair.

    A context manager: entering makes the namespaces and the pair and brings them up;
    leaving deletes the pair and ends the namespaces' holders.

    Raises:
        NamespacesUnavailableError: on entering, when ``unshare``, ``nsenter`` or ``ip`` is missing
            or the kernel refuses an unprivileged user and network namespace (a container
            without user namespaces); the reason names which. Any later step failing (the veth
            pair, an address) is a RuntimeError.
    """

    def __init__(self):
        self._holders: dict[str, subprocess.Popen] = {}

    def pid(self, host: str) -> int:
        """The process holding ``host``'s namespaces."""
        return self._holders[host].pid

    def net_namespace(self, host: str) -> str:
        """``host``'s network namespace as ``/proc/<pid>/ns/net`` names it ('net:[...]')."""
        return _net_namespace(self.pid(host))

    def command_prefix(self, host: str) -> list[str]:
        """The words that run a command on ``host`` (its user and network namespaces)."""
        return ['nsenter', f'--target={self.pid(host)}', '--user', '--net',
                '--preserve-credentials']

    def run(self, host: str, *command: str) -> str:
        """Run a command on ``host`` and return its output; a failure raises RuntimeError."""
        done = subprocess.run(self.command_prefix(host) + list(command), capture_output=True,
                              text=True, timeout=_SETUP_TIMEOUT_S, stdin=subprocess.DEVNULL)
        if done.returncode:
            raise RuntimeError(f'on {host}: {" ".join(command)} failed ({done.returncode}): '
                               f'{done.stderr.strip()}')
        return done.stdout

    def interface_bytes(self, host: str) -> tuple[int, int]:
        """Bytes received and sent so far by ``host``'s end of the veth pair."""
        for line in Path(f'/proc/{self.pid(host)}/net/dev').read_text().splitlines():
            name, _, counters = line.partition(':')
            if name.strip() == INTERFACES[host]:
                fields = counters.split()
                return int(fields[0]), int(fields[8])
        raise RuntimeError(f'{INTERFACES[host]} is not on {host}')

    def __enter__(self) -> 'TwoHosts':
        missing = [tool for tool in ('unshare', 'nsenter', 'ip') if shutil.which(tool) is None]
        if missing:
            raise NamespacesUnavailableError(f'{", ".join(missing)} not found (util-linux, '
                                        f'iproute2)')
        try:
            own = _net_namespace(os.getpid())
            self._hold('cameras', ['unshare', '--user', '--map-root-user', '--net'], (own,))
        except RuntimeError as error:
            self.__exit__()
            raise NamespacesUnavailableError(
                f'unprivileged user and network namespaces are not permitted here: {error}'
            ) from None
        try:
            self._hold('compute', self.command_prefix('cameras') + ['unshare', '--net'],
                       (own, self.net_namespace('cameras')))
            self.run('cameras', 'ip', 'link', 'add', INTERFACES['cameras'], 'type', 'veth',
                     'peer', 'name', INTERFACES['compute'], 'netns', str(self.pid('compute')))
            for host in HOSTS:
                interface = INTERFACES[host]
                self.run(host, 'ip', 'address', 'add', f'{ADDRESSES[host]}/{PREFIX_LENGTH}',
                         'dev', interface)
                self.run(host, 'ip', 'link', 'set', 'lo', 'up')
                self.run(host, 'ip', 'link', 'set', interface, 'up')
                self.run(host, 'ip', 'route', 'add', '224.0.0.0/4', 'dev', interface)
        except BaseException:
            self.__exit__()
            raise
        return self

    def _hold(self, host: str, unshare: list[str], not_in: tuple[str, ...]) -> None:
        """Start ``host``'s holder and wait until it is in a network namespace of its own."""
        holder = subprocess.Popen(unshare + ['sh', '-c', 'read line'], stdin=subprocess.PIPE,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self._holders[host] = holder
        deadline = time.monotonic() + _SETUP_TIMEOUT_S
        while True:
            if holder.poll() is not None:
                raise RuntimeError(f'{" ".join(unshare)}: '
                                   f'{holder.stderr.read().decode(errors="replace").strip()}')
            try:
                if _net_namespace(holder.pid) not in not_in:
                    return
            except OSError:
                pass   # between nsenter's exec and unshare's: try again
            if time.monotonic() > deadline:
                raise RuntimeError(f'{host}: no namespace of its own after '
                                   f'{_SETUP_TIMEOUT_S:g} s')
            time.sleep(0.01)

    def __exit__(self, *exc) -> None:
        if 'cameras' in self._holders and self._holders['cameras'].poll() is None:
            # Deleting one end deletes both; ending the namespaces would too, but only once
            # every process in them has gone.
            subprocess.run(self.command_prefix('cameras') + [
                'ip', 'link', 'delete', INTERFACES['cameras']], capture_output=True,
                timeout=_SETUP_TIMEOUT_S, stdin=subprocess.DEVNULL)
        for holder in reversed(list(self._holders.values())):
            if holder.poll() is None:
                holder.stdin.close()
                try:
                    holder.wait(timeout=_SETUP_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    holder.kill()
                    holder.wait(timeout=_SETUP_TIMEOUT_S)
            for stream in (holder.stdin, holder.stderr):
                if stream and not stream.closed:
                    stream.close()
        self._holders.clear()
