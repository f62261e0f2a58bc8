{
  "version": "3.8",
  "services": {
    "coordinator": {
      "image": "glimpse:latest",
      "build": { "context": "..", "dockerfile": "deploy/Dockerfile" },
      "entrypoint": ["/usr/local/bin/glimpse"],
      "command": [
        "serve",
        "--listen", "0.0.0.0:50051",
        "--state", "/state/glimpse.db",
        "--cache", "/cache",
        "--metrics", "0.0.0.0:9100",
        "--submit-token-file", "/run/secrets/glimpse_submit_token",
        "--worker-token-file", "/run/secrets/glimpse_worker_token"
      ],
      "ports": ["50051:50051", "9100:9100"],
      "volumes": ["state:/state", "cache:/cache"],
      "secrets": ["glimpse_submit_token", "glimpse_worker_token"],
      "stop_grace_period": "30s",
      "restart": "unless-stopped"
    },
    "worker": {
      "image": "glimpse:latest",
      "entrypoint": ["/usr/local/bin/glimpse-worker"],
      "command": [
        "--coordinator", "http://coordinator:50051",
        "--cache", "/cache",
        "--token-file", "/run/secrets/glimpse_worker_token",
        "--log-format", "json"
      ],
      "volumes": ["cache:/cache"],
      "secrets": ["glimpse_worker_token"],
      "depends_on": ["coordinator"],
      "deploy": { "replicas": 2 },
      "stop_signal": "SIGTERM",
      "stop_grace_period": "90s",
      "restart": "unless-stopped"
    }
  },
  "volumes": {
    "state": {},
    "cache": {}
  },
  "secrets": {
    "glimpse_submit_token": { "file": "./secrets/submit-token" },
    "glimpse_worker_token": { "file": "./secrets/worker-token" }
  }
}
