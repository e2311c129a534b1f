apiVersion: apps/v1
kind: Deployment
metadata:
  name: props-worker
spec:
  template:
    spec:
      containers:
        - name: worker
          env:
            - name: PROPS_ROUTER
              value: tls/props-router:7447
            - name: PROPS_ZENOH_CONFIG
              value: /etc/props/zenoh/worker-secure.json5
          volumeMounts:
            - name: certs
              mountPath: /etc/props/certs
              readOnly: true
      volumes:
        - name: certs
          secret:
            secretName: props-certs
            defaultMode: 0440
            items:
              - {key: ca.pem, path: ca.pem}
              - {key: worker.pem, path: worker.pem}
              - {key: worker-key.pem, path: worker-key.pem}
