apiVersion: batch/v1
kind: Job
metadata:
  name: props-coordinator
spec:
  template:
    spec:
      containers:
        - name: coordinator
          env:
            - name: PROPS_ROUTER
              value: tls/props-router:7447
            - name: PROPS_ZENOH_CONFIG
              value: /etc/props/zenoh/coordinator-secure.json5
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
              - {key: coordinator.pem, path: coordinator.pem}
              - {key: coordinator-key.pem, path: coordinator-key.pem}
