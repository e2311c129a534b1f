apiVersion: apps/v1
kind: Deployment
metadata:
  name: props-router
spec:
  template:
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: router
          image: props-worker
          command: ["props-coord"]
          args: ["router", "--zenoh-config", "$(PROPS_ROUTER_CONFIG)"]
          resources:
            requests: {cpu: 250m, memory: 128Mi}
            limits: {memory: 512Mi}
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
