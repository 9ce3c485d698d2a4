/*
 * bench_handler.c -- the C twin of tools/bench_handler.py and tca-bench-handler
 * (modules/rust/src/bin/tca-bench-handler.rs), for `tca bench route --handler c`.
 *
 * Module "bench-handler" (capacity 64) handling `bench.echo` (TCA_HANDLE_INLINE: on
 * zenoh's thread) and `bench.echo_threaded` (on a worker), both with format and reply
 * format `{int, [double:6]}`, plus a raw zenoh queryable on `bench/raw` that replies
 * with the query's payload (the baseline of the bench).
 *
 * Central from `--connect ENDPOINT` or $TCA_CENTRAL. Serves until SIGTERM/SIGINT, or
 * until stdin closes when started with `--stdin-eof`. Prints one line on stderr once it
 * is registered and serving.
 */
#include <stdio.h>
#include <string.h>

#include <tca.h>

static const char *FORMAT = "{int, [double:6]}"; /* 52 bytes of body */

/* Echo: the reply is a copy of the request (the library frees it). */
static int echo(const tca_value *in, tca_value **out, tca_error *err, void *user_data) {
    (void)user_data;
    *out = tca_value_clone(in);
    if (*out == NULL) {
        err->code = TCA_E_INTERNAL;
        snprintf(err->message, sizeof err->message, "could not copy the request");
        return 1;
    }
    return 0;
}

static int raw_echo(const uint8_t *payload, size_t len, tca_buffer *reply, void *user_data) {
    (void)user_data;
    return tca_buffer_append(reply, payload, len) == TCA_OK ? 0 : 1;
}

static int fail(const char *what, const tca_error *err) {
    fprintf(stderr, "bench_handler: %s: %s\n", what, err->message);
    return 1;
}

int main(int argc, char **argv) {
    const char *endpoint = NULL;
    int stdin_eof = 0;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--connect") == 0 && i + 1 < argc) {
            endpoint = argv[++i];
        } else if (strcmp(argv[i], "--stdin-eof") == 0) {
            stdin_eof = 1;
        } else {
            fprintf(stderr, "bench_handler: unknown argument \"%s\" (use --connect ENDPOINT, --stdin-eof)\n", argv[i]);
            return 2;
        }
    }
    tca_error err;
    tca_module *m = tca_module_new("bench-handler", endpoint, NULL, NULL, NULL, &err);
    if (m == NULL) {
        return fail("cannot make the module", &err);
    }
    int rc = 1;
    if (tca_module_resource(m, "bench-handler", 64, &err) != TCA_OK ||
        tca_module_handle_ex(m, "bench.echo", TCA_QUERY, FORMAT, FORMAT, TCA_HANDLE_INLINE, echo, NULL, &err) != TCA_OK ||
        tca_module_handle(m, "bench.echo_threaded", TCA_QUERY, FORMAT, FORMAT, echo, NULL, &err) != TCA_OK) {
        rc = fail("cannot register the handlers", &err);
        goto out;
    }
    if (tca_module_connect(m, &err) != TCA_OK) {
        rc = fail("cannot connect", &err);
        goto out;
    }
    if (tca_module_raw_queryable(m, "bench/raw", raw_echo, NULL, &err) != TCA_OK) {
        rc = fail("cannot declare bench/raw", &err);
        goto out;
    }
    if (stdin_eof) {
        tca_module_stop_on_stdin_eof(m);
    }
    fprintf(stderr, "bench_handler: serving at %s as %s\n", tca_module_address(m), tca_module_name(m));
    rc = tca_module_run(m, &err) == TCA_OK ? 0 : fail("run", &err);
out:
    tca_module_free(m);
    return rc;
}
