"""The deployment files agree with the code: compose.yaml's services, settings and
commands, and the proxy's upstreams."""

from pathlib import Path

import yaml

from cli.main import COMMANDS
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


def test_compose_runs_replicas_workers_redis_and_a_proxy():
    doc = yaml.safe_load((ROOT / "compose.yaml").read_text())
    services = doc["services"]
    assert {"redis", "api1", "api2", "worker", "proxy"} <= set(services)
    fields = set(Settings.model_fields)
    for name in ("api1", "api2", "worker"):
        svc = services[name]
        env = svc["environment"]
        assert env["SPLATPOSE_JOB_ENGINE"] == "celery"
        for key in env:  # every setting named exists (a typo would be silently ignored)
            assert key.startswith("SPLATPOSE_") and key[10:].lower() in fields, key
        cmd = svc["command"]
        assert cmd[0] == "splatpose" and cmd[1] in COMMANDS
        assert any(v.endswith(":/var/lib/splatpose") for v in svc["volumes"])  # shared
    assert services["api1"]["command"][1] == "serve" == services["api2"]["command"][1]
    assert services["worker"]["command"][1] == "worker"
    assert "redis://redis:6379" in services["api1"]["environment"]["SPLATPOSE_BROKER_URL"]
    nginx = (ROOT / "deploy" / "nginx.conf").read_text()
    assert "server api1:8000" in nginx and "server api2:8000" in nginx
    assert any("deploy/nginx.conf" in v for v in services["proxy"]["volumes"])
