{
  "apiVersion": "v1",
  "kind": "List",
  "items": [
    {
      "apiVersion": "v1",
      "kind": "PersistentVolumeClaim",
      "metadata": { "name": "glimpse-cache", "labels": { "app.kubernetes.io/part-of": "glimpse" } },
      "spec": {
        "accessModes": ["ReadWriteMany"],
        "storageClassName": "nfs",
        "resources": { "requests": { "storage": "200Gi" } }
      }
    },
    {
      "apiVersion": "v1",
      "kind": "Service",
      "metadata": { "name": "glimpse-coordinator", "labels": { "app.kubernetes.io/name": "glimpse-coordinator" } },
      "spec": {
        "selector": { "app.kubernetes.io/name": "glimpse-coordinator" },
        "ports": [
          { "name": "grpc", "port": 50051, "targetPort": "grpc", "protocol": "TCP" },
          { "name": "metrics", "port": 9100, "targetPort": "metrics", "protocol": "TCP" }
        ]
      }
    },
    {
      "apiVersion": "apps/v1",
      "kind": "StatefulSet",
      "metadata": { "name": "glimpse-coordinator", "labels": { "app.kubernetes.io/name": "glimpse-coordinator" } },
      "spec": {
        "serviceName": "glimpse-coordinator",
        "replicas": 1,
        "selector": { "matchLabels": { "app.kubernetes.io/name": "glimpse-coordinator" } },
        "template": {
          "metadata": { "labels": { "app.kubernetes.io/name": "glimpse-coordinator" } },
          "spec": {
            "terminationGracePeriodSeconds": 30,
            "securityContext": { "runAsUser": 10001, "runAsNonRoot": true, "fsGroup": 10001 },
            "containers": [
              {
                "name": "coordinator",
                "image": "glimpse:latest",
                "command": ["/usr/local/bin/glimpse"],
                "args": [
                  "serve",
                  "--listen", "0.0.0.0:50051",
                  "--state", "/state/glimpse.db",
                  "--cache", "/cache",
                  "--metrics", "0.0.0.0:9100",
                  "--submit-token-file", "/var/run/glimpse/submit-token",
                  "--worker-token-file", "/var/run/glimpse/worker-token",
                  "--log-format", "json"
                ],
                "ports": [
                  { "name": "grpc", "containerPort": 50051 },
                  { "name": "metrics", "containerPort": 9100 }
                ],
                "readinessProbe": { "grpc": { "port": 50051 }, "periodSeconds": 5 },
                "livenessProbe": { "grpc": { "port": 50051 }, "periodSeconds": 10, "failureThreshold": 6 },
                "resources": { "requests": { "cpu": "500m", "memory": "512Mi" } },
                "volumeMounts": [
                  { "name": "state", "mountPath": "/state" },
                  { "name": "cache", "mountPath": "/cache" },
                  { "name": "tokens", "mountPath": "/var/run/glimpse", "readOnly": true }
                ]
              }
            ],
            "volumes": [
              { "name": "cache", "persistentVolumeClaim": { "claimName": "glimpse-cache" } },
              {
                "name": "tokens",
                "secret": {
                  "secretName": "glimpse-tokens",
                  "items": [
                    { "key": "submit-token", "path": "submit-token" },
                    { "key": "worker-token", "path": "worker-token" }
                  ]
                }
              }
            ]
          }
        },
        "volumeClaimTemplates": [
          {
            "metadata": { "name": "state" },
            "spec": {
              "accessModes": ["ReadWriteOnce"],
              "resources": { "requests": { "storage": "5Gi" } }
            }
          }
        ]
      }
    },
    {
      "apiVersion": "apps/v1",
      "kind": "Deployment",
      "metadata": { "name": "glimpse-worker", "labels": { "app.kubernetes.io/name": "glimpse-worker" } },
      "spec": {
        "replicas": 2,
        "selector": { "matchLabels": { "app.kubernetes.io/name": "glimpse-worker" } },
        "template": {
          "metadata": { "labels": { "app.kubernetes.io/name": "glimpse-worker" } },
          "spec": {
            "terminationGracePeriodSeconds": 90,
            "securityContext": { "runAsUser": 10001, "runAsNonRoot": true, "fsGroup": 10001 },
            "containers": [
              {
                "name": "worker",
                "image": "glimpse:latest",
                "command": ["/usr/local/bin/glimpse-worker"],
                "args": [
                  "--coordinator", "http://glimpse-coordinator:50051",
                  "--cache", "/cache",
                  "--token-file", "/var/run/glimpse/worker-token",
                  "--drain-timeout-s", "60",
                  "--stop-grace-s", "80",
                  "--log-format", "json"
                ],
                "env": [
                  { "name": "GLIMPSE_WORKER_THREADS", "valueFrom": { "resourceFieldRef": { "resource": "limits.cpu", "divisor": "1" } } }
                ],
                "resources": {
                  "requests": { "cpu": "2", "memory": "2Gi" },
                  "limits": { "cpu": "2", "memory": "8Gi" }
                },
                "volumeMounts": [
                  { "name": "cache", "mountPath": "/cache" },
                  { "name": "tokens", "mountPath": "/var/run/glimpse", "readOnly": true }
                ]
              }
            ],
            "volumes": [
              { "name": "cache", "persistentVolumeClaim": { "claimName": "glimpse-cache" } },
              {
                "name": "tokens",
                "secret": {
                  "secretName": "glimpse-tokens",
                  "items": [ { "key": "worker-token", "path": "worker-token" } ]
                }
              }
            ]
          }
        }
      }
    },
    {
      "apiVersion": "autoscaling/v2",
      "kind": "HorizontalPodAutoscaler",
      "metadata": { "name": "glimpse-worker" },
      "spec": {
        "scaleTargetRef": { "apiVersion": "apps/v1", "kind": "Deployment", "name": "glimpse-worker" },
        "minReplicas": 1,
        "maxReplicas": 32,
        "metrics": [
          { "type": "Resource", "resource": { "name": "cpu", "target": { "type": "Utilization", "averageUtilization": 70 } } }
        ],
        "behavior": { "scaleDown": { "stabilizationWindowSeconds": 300 } }
      }
    }
  ]
}
