# The actors: as many as `replicas` (kubectl scale deployment/tfd-actors --replicas=N); each
# claims a free id. Their spool (unacknowledged chunks) lives as long as the pod.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: tfd-actors
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/component: actor
    spec:
      terminationGracePeriodSeconds: 30  # actor.drain_s to deliver what it holds
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        fsGroup: 1000
      containers:
        - name: actor
          image: tfdueling
          command: ["tfd", "actor", "--id", "auto", "--config", "/etc/tfd/config/config.toml"]
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 3Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: data, mountPath: /var/lib/tfd}
            - {name: tmp, mountPath: /tmp}
            - {name: auth, mountPath: /etc/tfd/auth, readOnly: true}
            - {name: config, mountPath: /etc/tfd/config, readOnly: true}
      volumes:
        - name: data
          emptyDir: {}
        - name: tmp
          emptyDir: {}
        - name: auth
          secret: {secretName: tfd-auth-actor, defaultMode: 0400}
        - name: config
          configMap: {name: tfd-config}
