# Rollout workers: stateless, scale them at will (kubectl scale deployment/props-worker
# --replicas=N, or the HorizontalPodAutoscaler in worker-hpa.yaml). One simulation process per
# pod (--procs 1, one CPU requested), so the scheduler spreads the work over the nodes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: props-worker
  labels:
    app.kubernetes.io/name: props-worker
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: props-worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: props-worker
    spec:
      # SIGTERM: the worker finishes its submission attempt and leaves; leases in flight are reissued.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: worker
          image: props-worker
          env:
            - name: PROPS_ROUTER
              value: tcp/props-router:7447
            - name: PROPS_ZENOH_CONFIG
              value: /etc/props/zenoh/worker.json5
            - name: PROPS_PROCS
              value: "1"
          args: ["--connect", "$(PROPS_ROUTER)", "--procs", "$(PROPS_PROCS)", "--zenoh-config", "$(PROPS_ZENOH_CONFIG)"]
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - name: zenoh-config
              mountPath: /etc/props/zenoh
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: zenoh-config
          configMap:
            name: props-zenoh
        - name: tmp
          emptyDir: {}
