apiVersion: 1
providers:
  - name: warden
    folder: Warden
    type: file
    disableDeletion: false
    options:
      path: /var/lib/grafana/dashboards
