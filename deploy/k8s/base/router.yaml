# The Zenoh router (zenohd) that the coordinator and every worker join as clients.
# Workers outside the cluster: make the Service a LoadBalancer (or NodePort) and open 7447/tcp.
# Without the zenohd image: the component ../python-router runs `props-coord router` from the
# worker image instead, with the same profile (PROPS_ROUTER_CONFIG).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: props-router
  labels:
    app.kubernetes.io/name: props-router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: props-router
  template:
    metadata:
      labels:
        app.kubernetes.io/name: props-router
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 65534
        runAsGroup: 65534
        fsGroup: 65534
      containers:
        - name: router
          # zenohd of the same zenoh release line as eclipse-zenoh in pyproject.toml (1.x).
          image: eclipse/zenoh:1.10.2
          env:
            - name: PROPS_ROUTER_CONFIG
              value: /etc/props/zenoh/router.json5
          args: ["-c", "$(PROPS_ROUTER_CONFIG)"]
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            initialDelaySeconds: 10
            periodSeconds: 20
          resources:
            requests: {cpu: 250m, memory: 64Mi}
            limits: {memory: 512Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - name: zenoh-config
              mountPath: /etc/props/zenoh
              readOnly: true
      volumes:
        - name: zenoh-config
          configMap:
            name: props-zenoh
---
apiVersion: v1
kind: Service
metadata:
  name: props-router
  labels:
    app.kubernetes.io/name: props-router
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: props-router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
