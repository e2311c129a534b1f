apiVersion: apps/v1
kind: Deployment
metadata:
  name: props-router
spec:
  template:
    spec:
      containers:
        - name: router
          env:
            - name: PROPS_ROUTER_CONFIG
              value: /etc/props/zenoh/router-secure.json5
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
              - {key: router.pem, path: router.pem}
              - {key: router-key.pem, path: router-key.pem}
