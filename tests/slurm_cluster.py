"""A real single-node Slurm cluster for the tests: munged, slurmctld and slurmd from Debian's packages
(slurm-wlm, munge), started in a private folder with their own ports and no cgroups, stopped at the end.

`start_cluster()` returns a SlurmCluster whose `env` (SLURM_CONF) points Slurm's clients at it, or raises
ClusterUnavailable with the reason (not root, a package missing, a daemon that would not start), which the
tests turn into a skip. CI installs the packages (.ci/run); the daemons are started here.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

DAEMONS = ("munged", "slurmctld", "slurmd")
CLIENTS = ("sbatch", "squeue", "scontrol", "scancel", "sinfo")


class ClusterUnavailable(RuntimeError):
    pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _which(name: str) -> str | None:
    return shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/sbin/{name}") if os.path.exists(p)), None)


@dataclass
class SlurmCluster:
    folder: Path
    env: dict[str, str]
    pids: list[int] = field(default_factory=list)

    def run(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        done = subprocess.run(list(args), capture_output=True, text=True, env={**os.environ, **self.env}, timeout=60)
        if check and done.returncode != 0:
            raise RuntimeError(f"{' '.join(args)}: {done.stderr.strip()}")
        return done

    def job_state(self, job_id: str) -> str:
        """squeue's state of the job ("" once Slurm no longer lists it)."""
        out = self.run("squeue", "-h", "-j", job_id, "-o", "%T", check=False)
        return out.stdout.strip()

    def logs(self) -> str:
        parts = []
        for name in ("slurmctld.log", "slurmd.log"):
            path = self.folder / name
            if path.is_file():
                parts.append(f"== {name}\n" + "\n".join(path.read_text(errors="replace").splitlines()[-30:]))
        return "\n".join(parts)

    def stop(self) -> None:
        self.run("scancel", "--user", "root", check=False)
        for pid in reversed(self.pids):
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 10
        for pid in self.pids:
            while time.monotonic() < deadline:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                time.sleep(0.1)
        # A job step whose slurmd is gone waits for it forever (slurmstepd, and a job's own processes):
        # everything started with this cluster's SLURM_CONF goes, this process excepted.
        marker = f"SLURM_CONF={self.env['SLURM_CONF']}".encode()
        for proc in Path("/proc").iterdir():
            if not proc.name.isdigit() or int(proc.name) == os.getpid():
                continue
            try:
                if marker in (proc / "environ").read_bytes().split(b"\0"):
                    os.kill(int(proc.name), signal.SIGKILL)
            except (OSError, ProcessLookupError):
                pass
        shutil.rmtree(self.folder, ignore_errors=True)


def _pid(path: Path, timeout: float = 15.0) -> int:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            return int(path.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            time.sleep(0.1)
    raise ClusterUnavailable(f"{path.name} was not written: the daemon did not start")


def start_cluster() -> SlurmCluster:
    if os.geteuid() != 0:
        raise ClusterUnavailable("starting slurmd and munged needs root")
    missing = [name for name in DAEMONS + CLIENTS if _which(name) is None]
    if missing:
        raise ClusterUnavailable(f"not installed: {', '.join(missing)} (Debian packages slurm-wlm and munge)")
    if not Path("/etc/munge/munge.key").is_file():
        raise ClusterUnavailable("/etc/munge/munge.key is missing (the munge package creates it)")
    # Not under pytest's tmp_path: munged and the job steps need every parent folder to be traversable.
    folder = Path(tempfile.mkdtemp(prefix="ghost-pipe-slurm-"))
    folder.chmod(0o755)
    for sub in ("state", "spool"):
        (folder / sub).mkdir()
    host = socket.gethostname().split(".")[0]
    cpus = os.cpu_count() or 1
    conf = folder / "slurm.conf"
    conf.write_text("\n".join([
        "ClusterName=ghostpipe-test",
        f"SlurmctldHost={host}",
        "SlurmUser=root",
        "SlurmdUser=root",
        "AuthType=auth/munge",
        "CredType=cred/munge",
        f"AuthInfo=socket={folder}/munge.socket",
        f"StateSaveLocation={folder}/state",
        f"SlurmdSpoolDir={folder}/spool",
        f"SlurmctldPidFile={folder}/slurmctld.pid",
        f"SlurmdPidFile={folder}/slurmd.pid",
        f"SlurmctldLogFile={folder}/slurmctld.log",
        f"SlurmdLogFile={folder}/slurmd.log",
        f"SlurmctldPort={_free_port()}",
        f"SlurmdPort={_free_port()}",
        # No cgroups in a container: processes tracked by parentage, no task containment, no accounting.
        "ProctrackType=proctrack/linuxproc",
        "TaskPlugin=task/none",
        "JobAcctGatherType=jobacct_gather/none",
        "AccountingStorageType=accounting_storage/none",
        "SelectType=select/cons_tres",
        "SelectTypeParameters=CR_CPU",
        "MpiDefault=none",
        "SchedulerType=sched/backfill",
        "ReturnToService=2",
        "KillWait=10",
        "MinJobAge=600",
        f"NodeName={host} CPUs={cpus} RealMemory=2000 State=UNKNOWN",
        f"PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP",
        "",
    ]))
    cluster = SlurmCluster(folder, {"SLURM_CONF": str(conf)})
    env = {**os.environ, **cluster.env}
    try:
        subprocess.run([_which("munged"), "--force", f"--socket={folder}/munge.socket",
                        f"--pid-file={folder}/munged.pid", f"--log-file={folder}/munged.log",
                        f"--seed-file={folder}/munged.seed"], check=True, capture_output=True, env=env, timeout=30)
        cluster.pids.append(_pid(folder / "munged.pid"))
        subprocess.run([_which("slurmctld"), "-c"], check=True, capture_output=True, env=env, timeout=30)
        cluster.pids.append(_pid(folder / "slurmctld.pid"))
        subprocess.run([_which("slurmd")], check=True, capture_output=True, env=env, timeout=30)
        cluster.pids.append(_pid(folder / "slurmd.pid"))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            state = cluster.run("sinfo", "-h", "-o", "%T", check=False).stdout.strip()
            if state == "idle":
                return cluster
            time.sleep(0.5)
        raise ClusterUnavailable(f"the node did not become idle (sinfo: {state!r})\n{cluster.logs()}")
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, ClusterUnavailable) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        cluster.stop()
        if isinstance(exc, ClusterUnavailable):
            raise
        raise ClusterUnavailable(f"{' '.join(map(str, exc.cmd))} failed: "
                                 f"{detail.decode(errors='replace').strip()[:300]}") from None
