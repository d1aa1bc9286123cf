# The demonstration recorder, as the "recorder" identity: one pod (SQLite has one
# writer), its database on a volume of its own that outlives the pod.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: skillbus-demos
  labels:
    app.kubernetes.io/name: skillbus
    app.kubernetes.io/component: recorder
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests: { storage: 1Gi }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: skillbus-recorder
  labels:
    app.kubernetes.io/name: skillbus
    app.kubernetes.io/component: recorder
spec:
  replicas: 1
  strategy: { type: Recreate }   # never two recorders on one database
  selector:
    matchLabels:
      app.kubernetes.io/name: skillbus
      app.kubernetes.io/component: recorder
  template:
    metadata:
      labels:
        app.kubernetes.io/name: skillbus
        app.kubernetes.io/component: recorder
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: recorder
          image: skillbus:latest
          imagePullPolicy: IfNotPresent
          args: ["recorder", "--db", "data/demos.sqlite", "--config", "deploy/secrets/client-recorder.json5",
                 "--connect", "tls/skillbus-router:7447", "--connect-timeout", "120", "--ready-file", "/tmp/ready"]
          # Ready once it serves (skillbus.bus.ready): the file is written then, and removed when it stops.
          readinessProbe:
            exec: { command: ["test", "-f", "/tmp/ready"] }
            periodSeconds: 2
          resources:
            requests: { cpu: 250m, memory: 256Mi }
            limits: { memory: 1Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: ["ALL"] }
          volumeMounts:
            - { name: demos, mountPath: /skillbus/data }
            - { name: identity, mountPath: /skillbus/deploy/secrets, readOnly: true }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - name: demos
          persistentVolumeClaim: { claimName: skillbus-demos }
        - name: identity
          secret:
            secretName: skillbus-recorder
            defaultMode: 0440
            items:
              - { key: client-recorder.json5, path: client-recorder.json5 }
              - { key: ca-cert.pem, path: certs/ca-cert.pem }
        - name: tmp
          emptyDir: {}
