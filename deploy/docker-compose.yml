# A two-site federation in containers: a hub router and the server on the "hub" network, a site
# router and two factories on the "site1" network; the site router is on both, so factories reach
# the server only through it, under mutual TLS, with the access control enforced there.
#
#   SERVERS="server hub site1" deploy/make-certs.sh deploy/certs factory1 factory2
#   kcfed-sim generate ... (or your recordings) into deploy/data/factory1, deploy/data/factory2
#   docker compose -f deploy/docker-compose.yml up --build
#
# deploy/certs holds private keys: it is git-ignored; never commit it or bake it into the image.
# The keys are mode 600: make them readable by the image's user (uid of 'kcfed'), e.g. with
# chown, or run the containers as your own uid (user: "${UID}").
x-kcfed: &kcfed
  image: kcfed:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: on-failure
  stop_signal: SIGTERM

services:
  hub:
    <<: *kcfed
    command: >-
      kcfed-router --listen tls/0.0.0.0:7447 --tls-ca /certs/ca.pem --tls-cert /certs/hub.pem
      --tls-key /certs/hub.key --mtls --acl /etc/kcfed/acl.json5
    volumes:
      - ./certs:/certs:ro
      - ./acl.json5:/etc/kcfed/acl.json5:ro
    networks: [hub]

  server:
    <<: *kcfed
    depends_on: [hub]
    command: >-
      kcfed-server --strategy fedavg --rounds 30 --min-clients 2 --no-progress
      --mode client --connect tls/hub:7447 --state /state
      --tls-ca /certs/ca.pem --tls-cert /certs/server.pem --tls-key /certs/server.key --mtls
    volumes:
      - ./certs:/certs:ro
      - server-state:/state
    networks: [hub]

  site1:
    <<: *kcfed
    command: >-
      kcfed-router --listen tls/0.0.0.0:7447 --connect tls/hub:7447 --tls-ca /certs/ca.pem
      --tls-cert /certs/site1.pem --tls-key /certs/site1.key --mtls --acl /etc/kcfed/acl.json5
    volumes:
      - ./certs:/certs:ro
      - ./acl.json5:/etc/kcfed/acl.json5:ro
    networks: [hub, site1]

  factory1:
    <<: *kcfed
    depends_on: [site1]
    command: >-
      kcfed-client --id factory1 --connect tls/site1:7447 --data /data --join-timeout 0
      --tls-ca /certs/ca.pem --tls-cert /certs/factory1.pem --tls-key /certs/factory1.key --mtls
    volumes:
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/factory1.pem:/certs/factory1.pem:ro
      - ./certs/factory1.key:/certs/factory1.key:ro
      - ./data/factory1:/data
    networks: [site1]

  factory2:
    <<: *kcfed
    depends_on: [site1]
    command: >-
      kcfed-client --id factory2 --connect tls/site1:7447 --data /data --join-timeout 0
      --tls-ca /certs/ca.pem --tls-cert /certs/factory2.pem --tls-key /certs/factory2.key --mtls
    volumes:
      - ./certs/ca.pem:/certs/ca.pem:ro
      - ./certs/factory2.pem:/certs/factory2.pem:ro
      - ./certs/factory2.key:/certs/factory2.key:ro
      - ./data/factory2:/data
    networks: [site1]

networks:
  hub: {}
  site1: {}

volumes:
  server-state: {}
