# Envoy in front of the `pose` replicas of the compose `scale` profile (docker-compose.yml mounts it
# at /etc/envoy/envoy.yaml). Routes only to replicas whose GET /readyz answers 200:
#   - STRICT_DNS: Docker's DNS answers `pose` with one A record per running replica, re-read every
#     5 s, so `docker compose --profile scale up --scale pose=N` needs no change here;
#   - active health checks on /readyz every 2 s (a replica still loading, or shutting down, answers
#     503 and gets no traffic); healthy_panic_threshold 0: never spill onto unready replicas;
#   - LEAST_REQUEST: a replica busy with a slow frame gets fewer new ones than round robin gives it;
#   - a request whose connection is refused or reset before an answer is retried on another replica.
admin:
  address:
    socket_address: {address: 127.0.0.1, port_value: 9901}

static_resources:
  listeners:
    - name: pose
      address:
        socket_address: {address: 0.0.0.0, port_value: 8000}
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: pose
                # /estimate bodies up to the service's 32 MiB limit are streamed, not buffered.
                stream_idle_timeout: 60s
                route_config:
                  name: pose
                  virtual_hosts:
                    - name: pose
                      domains: ["*"]
                      routes:
                        - match: {prefix: "/"}
                          route:
                            cluster: pose
                            timeout: 60s
                            retry_policy:
                              retry_on: connect-failure,refused-stream,reset
                              num_retries: 2
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router

  clusters:
    - name: pose
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      dns_refresh_rate: 5s
      respect_dns_ttl: false
      lb_policy: LEAST_REQUEST
      connect_timeout: 2s
      load_assignment:
        cluster_name: pose
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: {address: pose, port_value: 8000}
      health_checks:
        - timeout: 2s
          interval: 2s
          unhealthy_threshold: 1
          healthy_threshold: 1
          no_traffic_interval: 2s
          http_health_check:
            path: /readyz
      common_lb_config:
        healthy_panic_threshold: {value: 0}
      ignore_health_on_host_removal: true
