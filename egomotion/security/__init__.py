"""Securing the streaming plane with zenoh's own means: mutual TLS and an access-control list (docs/deployment.md).

- ``acl``: the rules of a fleet (each vehicle its own keys; only workers declare worker tokens and publish results);
- ``configs``: the router's and the clients' zenoh configurations (TLS, mTLS, the ACL);
- ``pki``: a certificate authority and certificates for a test or a first deployment (the ``openssl`` command).

``egomotion secure-zenoh`` writes all of it into one folder.
"""
