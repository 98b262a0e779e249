"""Securing the streaming plane with zenoh's own means: mutual TLS and an access-control list (docs/deployment.md).

- ``acl``: the rules of a fleet (each vehicle its own keys; each worker certificate its own key space, where only it
  declares worker tokens and publishes results);
- ``identity``: the worker ids a worker certificate may use, and the certificate a client configuration shows;
- ``configs``: the router's and the clients' zenoh configurations (TLS, mTLS, the ACL);
- ``pki``: a certificate authority and certificates for a test or a first deployment (the ``openssl`` command).

``egomotion secure-zenoh`` writes all of it into one folder.
"""
