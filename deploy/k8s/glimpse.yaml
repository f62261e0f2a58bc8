# Glimpse on Kubernetes (1.30 or later: gRPC probes, autoscaling/v2).
#
# Create the tokens first, then apply:
#
#   kubectl create secret generic glimpse-tokens \
#     --from-literal=submit-token="$(head -c 32 /dev/urandom | base64)" \
#     --from-literal=worker-token="$(head -c 32 /dev/urandom | base64)"
#   kubectl apply -f deploy/k8s/glimpse.yaml
#
# See deploy/README.md. tests/tests/deploy.rs checks every flag, port, mount and token path here
# against the binaries, and each item against the API's schemas.
apiVersion: v1
kind: List
items:
  # The frame cache, shared by the coordinator and every worker: it must be ReadWriteMany.
  # `nfs` is an example; use any storage class that offers RWX.
  - apiVersion: v1
    kind: PersistentVolumeClaim
    metadata:
      name: glimpse-cache
      labels:
        app.kubernetes.io/part-of: glimpse
    spec:
      accessModes: [ReadWriteMany]
      storageClassName: nfs
      resources:
        requests:
          storage: 200Gi

  # Clients and workers reach the coordinator through this Service.
  - apiVersion: v1
    kind: Service
    metadata:
      name: glimpse-coordinator
      labels:
        app.kubernetes.io/name: glimpse-coordinator
    spec:
      selector:
        app.kubernetes.io/name: glimpse-coordinator
      ports:
        - name: grpc
          port: 50051
          targetPort: grpc
          protocol: TCP
        - name: metrics
          port: 9100
          targetPort: metrics
          protocol: TCP

  # The coordinator: one replica, its journal on a volume claim of its own.
  - apiVersion: apps/v1
    kind: StatefulSet
    metadata:
      name: glimpse-coordinator
      labels:
        app.kubernetes.io/name: glimpse-coordinator
    spec:
      serviceName: glimpse-coordinator
      replicas: 1 # one coordinator per journal
      selector:
        matchLabels:
          app.kubernetes.io/name: glimpse-coordinator
      template:
        metadata:
          labels:
            app.kubernetes.io/name: glimpse-coordinator
        spec:
          terminationGracePeriodSeconds: 30
          securityContext:
            runAsUser: 10001
            runAsNonRoot: true
            fsGroup: 10001
          containers:
            - name: coordinator
              image: glimpse:latest
              command: [/usr/local/bin/glimpse]
              args:
                - serve
                - --listen
                - 0.0.0.0:50051
                - --state
                - /state/glimpse.db
                - --cache
                - /cache
                - --metrics
                - 0.0.0.0:9100
                # The token files come from the `glimpse-tokens` Secret, mounted below.
                - --submit-token-file
                - /var/run/glimpse/submit-token
                - --worker-token-file
                - /var/run/glimpse/worker-token
                - --log-format
                - json
              ports:
                - name: grpc
                  containerPort: 50051
                - name: metrics
                  containerPort: 9100
              # Both probes ask the gRPC health service (grpc.health.v1.Health).
              readinessProbe:
                grpc:
                  port: 50051
                periodSeconds: 5
              livenessProbe:
                grpc:
                  port: 50051
                periodSeconds: 10
                failureThreshold: 6
              resources:
                requests:
                  cpu: 500m
                  memory: 512Mi
              volumeMounts:
                - name: state
                  mountPath: /state
                - name: cache
                  mountPath: /cache
                - name: tokens
                  mountPath: /var/run/glimpse
                  readOnly: true
          volumes:
            - name: cache
              persistentVolumeClaim:
                claimName: glimpse-cache
            - name: tokens
              secret:
                secretName: glimpse-tokens
                items:
                  - key: submit-token
                    path: submit-token
                  - key: worker-token
                    path: worker-token
      # The journal (SQLite): `state`, mounted at /state above.
      volumeClaimTemplates:
        - metadata:
            name: state
          spec:
            accessModes: [ReadWriteOnce]
            resources:
              requests:
                storage: 5Gi

  # Workers: stateless, scaled by the autoscaler below.
  - apiVersion: apps/v1
    kind: Deployment
    metadata:
      name: glimpse-worker
      labels:
        app.kubernetes.io/name: glimpse-worker
    spec:
      replicas: 2
      selector:
        matchLabels:
          app.kubernetes.io/name: glimpse-worker
      template:
        metadata:
          labels:
            app.kubernetes.io/name: glimpse-worker
        spec:
          # Longer than --stop-grace-s, which is longer than --drain-timeout-s: on SIGTERM a
          # worker stops leasing, finishes or releases its task and exits 0 before the kill.
          terminationGracePeriodSeconds: 90
          securityContext:
            runAsUser: 10001
            runAsNonRoot: true
            fsGroup: 10001
          containers:
            - name: worker
              image: glimpse:latest
              command: [/usr/local/bin/glimpse-worker]
              args:
                - --coordinator
                - http://glimpse-coordinator:50051
                - --cache
                - /cache
                - --token-file
                - /var/run/glimpse/worker-token
                - --drain-timeout-s
                - "60"
                - --stop-grace-s
                - "80"
                - --log-format
                - json
              env:
                # As many render threads as the CPU limit allows.
                - name: GLIMPSE_WORKER_THREADS
                  valueFrom:
                    resourceFieldRef:
                      resource: limits.cpu
                      divisor: "1"
              resources:
                requests:
                  cpu: "2"
                  memory: 2Gi
                limits:
                  cpu: "2"
                  memory: 8Gi
              volumeMounts:
                - name: cache
                  mountPath: /cache
                - name: tokens
                  mountPath: /var/run/glimpse
                  readOnly: true
          volumes:
            - name: cache
              persistentVolumeClaim:
                claimName: glimpse-cache
            # Workers get only the worker token.
            - name: tokens
              secret:
                secretName: glimpse-tokens
                items:
                  - key: worker-token
                    path: worker-token

  # 1 to 32 workers, on CPU load.
  - apiVersion: autoscaling/v2
    kind: HorizontalPodAutoscaler
    metadata:
      name: glimpse-worker
    spec:
      scaleTargetRef:
        apiVersion: apps/v1
        kind: Deployment
        name: glimpse-worker
      minReplicas: 1
      maxReplicas: 32
      metrics:
        - type: Resource
          resource:
            name: cpu
            target:
              type: Utilization
              averageUtilization: 70
      # Wait five minutes of low load before removing workers.
      behavior:
        scaleDown:
          stabilizationWindowSeconds: 300
