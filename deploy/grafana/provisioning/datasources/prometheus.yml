# Grafana's data source: the compose cluster's Prometheus, by its service name. The dashboard does not name this uid:
# it takes its data source from its variable DS_PROMETHEUS (type prometheus; Grafana selects the default one, this
# one), so the same JSON also imports into another Grafana (Dashboards -> Import asks which data source).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s
