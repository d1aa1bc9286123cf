# Rollout workers: one process per pod (request one core), as the "worker" identity.
# Scale with `kubectl -n skillbus scale deployment skillbus-worker --replicas=N` (or an
# HorizontalPodAutoscaler); a worker that goes away loses nothing: the learner sends its
# roll-outs elsewhere. Each pod's name is its worker id's host part.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: skillbus-worker
  labels:
    app.kubernetes.io/name: skillbus
    app.kubernetes.io/component: worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: skillbus
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: skillbus
        app.kubernetes.io/component: worker
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: worker
          image: skillbus-worker:latest
          imagePullPolicy: IfNotPresent
          args: ["worker", "-n", "1", "--config", "deploy/secrets/client-worker.json5",
                 "--connect", "tls/skillbus-router:7447", "--connect-timeout", "120", "--ready-file", "/tmp/ready"]
          # Ready once it serves (skillbus.bus.ready): the file is written then, and removed when it stops.
          readinessProbe:
            exec: { command: ["test", "-f", "/tmp/ready"] }
            periodSeconds: 2
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { memory: 1Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts:
            - { name: identity, mountPath: /skillbus/deploy/secrets, readOnly: true }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - name: identity
          secret:
            secretName: skillbus-worker
            defaultMode: 0440
            items:
              - { key: client-worker.json5, path: client-worker.json5 }
              - { key: ca-cert.pem, path: certs/ca-cert.pem }
        - name: tmp
          emptyDir: {}
