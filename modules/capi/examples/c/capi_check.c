/*
 * capi_check.c -- the C program tests/test_capi.py drives (also under valgrind and
 * -fsanitize=address,undefined). Three modes:
 *
 *   capi_check vectors PATH   the shared format vectors (modules/vectors/vectors.json):
 *                             every valid vector encodes to its bytes exactly and decodes
 *                             back to its value; invalid formats, bytes and values fail
 *                             with TCA_E_FORMAT / TCA_E_DATA. Prints a summary; exit 0 iff
 *                             all pass.
 *   capi_check args           NULL pointers, text that is not UTF-8 and values of the wrong
 *                             type give TCA_E_INVALID_ARGUMENT (or NULL), never a crash;
 *                             the value API round-trips. Exit 0 iff all checks pass.
 *   capi_check client [NAME]  a module (default "cclient") connected to $TCA_CENTRAL that
 *                             reads one command per line on stdin, fields separated by TABs,
 *                             and prints one JSON object per command on stdout:
 *                               query NAME JSON [TIMEOUT_S] | inform NAME JSON |
 *                               broadcast NAME JSON | goal NAME JSON | command NAME JSON |
 *                               wait NODE TIMEOUT_S | bb_get KEY | bb_set KEY JSON |
 *                               bb_constrain EXPR | bb_retract ID | bb_delete KEY |
 *                               bb_bounds KEY | quit
 *                             Success: {"ok": true, ...}; failure: {"ok": false, "code",
 *                             "const" (the header's name of the code), "kind", "msg",
 *                             "module", "message"}.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <tca.h>

static int failures = 0;

#define CHECK(cond, ...)                                                                                                \
    do {                                                                                                                \
        if (!(cond)) {                                                                                                  \
            failures++;                                                                                                 \
            fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__);                                                        \
            fprintf(stderr, __VA_ARGS__);                                                                               \
            fputc('\n', stderr);                                                                                        \
        }                                                                                                               \
    } while (0)

/* ---------------------------------------------------------------------------- helpers */

static char *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) {
        return NULL;
    }
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    char *buf = malloc((size_t)n + 1);
    if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
        free(buf);
        buf = NULL;
    }
    fclose(f);
    if (buf) {
        buf[n] = 0;
        if (len) {
            *len = (size_t)n;
        }
    }
    return buf;
}

static int hexval(char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static uint8_t *unhex(const char *s, size_t *len) {
    size_t n = strlen(s) / 2;
    uint8_t *b = malloc(n ? n : 1);
    for (size_t i = 0; i < n; i++) {
        b[i] = (uint8_t)(hexval(s[2 * i]) * 16 + hexval(s[2 * i + 1]));
    }
    *len = n;
    return b;
}

static const char *str_field(const tca_value *v, const char *name) {
    return tca_value_as_string(tca_value_get(v, name), NULL);
}

/* Equality as the Rust vector test's: an integer and a double differ, -0.0 keeps its sign. */
static int same(const tca_value *a, const tca_value *b) {
    tca_type ta = tca_value_type(a), tb = tca_value_type(b);
    if ((ta == TCA_INT || ta == TCA_UINT) && (tb == TCA_INT || tb == TCA_UINT)) {
        int64_t x, y;
        uint64_t ux, uy;
        if (tca_value_as_int(a, &x) && tca_value_as_int(b, &y)) return x == y;
        return tca_value_as_uint(a, &ux) && tca_value_as_uint(b, &uy) && ux == uy;
    }
    if (ta != tb) return 0;
    switch (ta) {
    case TCA_NULL:
        return 1;
    case TCA_BOOL: {
        bool x, y;
        return tca_value_as_bool(a, &x) && tca_value_as_bool(b, &y) && x == y;
    }
    case TCA_DOUBLE: {
        double x, y;
        tca_value_as_double(a, &x);
        tca_value_as_double(b, &y);
        return memcmp(&x, &y, sizeof x) == 0;
    }
    case TCA_STRING: {
        size_t n, m;
        const char *x = tca_value_as_string(a, &n), *y = tca_value_as_string(b, &m);
        return n == m && memcmp(x, y, n) == 0;
    }
    case TCA_ARRAY: {
        size_t n = tca_value_len(a);
        if (n != tca_value_len(b)) return 0;
        for (size_t i = 0; i < n; i++) {
            if (!same(tca_value_at(a, i), tca_value_at(b, i))) return 0;
        }
        return 1;
    }
    case TCA_STRUCT: {
        size_t n = tca_value_len(a);
        if (n != tca_value_len(b)) return 0;
        for (size_t i = 0; i < n; i++) {
            const char *k = tca_value_field_name(a, i);
            const tca_value *w = tca_value_get(b, k);
            if (w == NULL || !same(tca_value_at(a, i), w)) return 0;
        }
        return 1;
    }
    default:
        return 0;
    }
}

/* ---------------------------------------------------------------------------- vectors */

static int run_vectors(const char *path) {
    size_t n;
    char *text = read_file(path, &n);
    if (!text) {
        fprintf(stderr, "cannot read %s\n", path);
        return 2;
    }
    tca_error err;
    tca_value *doc = tca_value_from_json(text, &err);
    free(text);
    if (!doc) {
        fprintf(stderr, "%s: %s\n", path, err.message);
        return 2;
    }
    tca_formats *f = tca_formats_new();
    const tca_value *formats = tca_value_get(doc, "formats");
    for (size_t i = 0; i < tca_value_len(formats); i++) {
        const char *name = tca_value_field_name(formats, i);
        const char *ftext = tca_value_as_string(tca_value_at(formats, i), NULL);
        CHECK(tca_formats_define(f, name, ftext, &err) == TCA_OK, "define %s: %s", name, err.message);
    }
    int valid = 0, invalid = 0;
    const tca_value *vs = tca_value_get(doc, "valid");
    for (size_t i = 0; i < tca_value_len(vs); i++) {
        const tca_value *v = tca_value_at(vs, i);
        const char *name = str_field(v, "name"), *format = str_field(v, "format"), *hex = str_field(v, "hex");
        const tca_value *value = tca_value_get(v, "value");
        uint8_t *bytes = NULL;
        size_t len = 0;
        if (tca_formats_encode(f, format, value, &bytes, &len, &err) != TCA_OK) {
            CHECK(0, "%s: encode: %s", name, err.message);
        } else {
            size_t wl;
            uint8_t *want = unhex(hex, &wl);
            CHECK(len == wl && memcmp(bytes, want, len) == 0, "%s: encode gave %zu bytes, want %zu (%s)", name, len, wl,
                  len == wl ? "bytes differ" : "length differs");
            free(want);
            tca_bytes_free(bytes, len);
        }
        size_t bl;
        uint8_t *in = unhex(hex, &bl);
        tca_value *back = NULL;
        if (tca_formats_decode(f, format, in, bl, &back, &err) != TCA_OK) {
            CHECK(0, "%s: decode: %s", name, err.message);
        } else {
            if (!same(back, value)) {
                char *got = tca_value_to_json(back), *want = tca_value_to_json(value);
                CHECK(0, "%s: decode gave %.200s want %.200s", name, got ? got : "?", want ? want : "?");
                tca_string_free(got);
                tca_string_free(want);
            }
            tca_value_free(back);
        }
        free(in);
        valid++;
    }
    const tca_value *bad = tca_value_get(doc, "invalid_formats");
    for (size_t i = 0; i < tca_value_len(bad); i++) {
        const char *format = str_field(tca_value_at(bad, i), "format");
        uint8_t *bytes = NULL;
        size_t len = 0;
        tca_code rc = tca_formats_decode(f, format, (const uint8_t *)"", 0, NULL, &err);
        CHECK(rc == TCA_E_INVALID_ARGUMENT, "decode into NULL must be refused first");
        rc = tca_formats_encode(f, format, NULL, &bytes, &len, &err);
        CHECK(rc == TCA_E_FORMAT && bytes == NULL && len == 0, "invalid format %s: code %d (%s)", format, rc, err.message);
        CHECK(strcmp(err.kind, "format_error") == 0, "kind %s", err.kind);
        invalid++;
    }
    bad = tca_value_get(doc, "invalid_bytes");
    for (size_t i = 0; i < tca_value_len(bad); i++) {
        const tca_value *v = tca_value_at(bad, i);
        const char *format = str_field(v, "format");
        size_t bl;
        uint8_t *in = unhex(str_field(v, "hex"), &bl);
        tca_value *back = NULL;
        tca_code rc = tca_formats_decode(f, format, in, bl, &back, &err);
        CHECK(rc == TCA_E_DATA && back == NULL, "invalid bytes for %s (%s): code %d", format, str_field(v, "hex"), rc);
        tca_value_free(back);
        free(in);
        invalid++;
    }
    bad = tca_value_get(doc, "invalid_values");
    for (size_t i = 0; i < tca_value_len(bad); i++) {
        const tca_value *v = tca_value_at(bad, i);
        const char *format = str_field(v, "format");
        uint8_t *bytes = NULL;
        size_t len = 0;
        tca_code rc = tca_formats_encode(f, format, tca_value_get(v, "value"), &bytes, &len, &err);
        CHECK(rc == TCA_E_DATA && bytes == NULL, "invalid value for %s: code %d", format, rc);
        tca_bytes_free(bytes, len);
        invalid++;
    }
    tca_formats_free(f);
    tca_value_free(doc);
    printf("vectors: %d valid, %d invalid, %d failures\n", valid, invalid, failures);
    return failures == 0 && valid > 50 ? 0 : 1;
}

/* ------------------------------------------------------------------------------- args */

static int handler_noop(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)in, (void)out, (void)err, (void)ud;
    return 0;
}

static int run_args(void) {
    tca_error err;
    const char *bad = "\xff\xfe not utf-8";
    /* modules */
    CHECK(tca_module_new(NULL, NULL, NULL, NULL, NULL, &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT,
          "NULL name: %d", err.code);
    CHECK(strstr(err.message, "NULL") != NULL, "message: %s", err.message);
    CHECK(tca_module_new(bad, NULL, NULL, NULL, NULL, &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT,
          "bad UTF-8 name: %d", err.code);
    CHECK(strstr(err.message, "UTF-8") != NULL, "message: %s", err.message);
    CHECK(tca_module_new("ok", bad, NULL, NULL, NULL, &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT,
          "bad endpoint: %d", err.code);
    CHECK(tca_module_new_lang("ok", "c c", NULL, NULL, NULL, NULL, &err) == NULL &&
              err.code == TCA_E_INVALID_ARGUMENT && strstr(err.message, "lang") != NULL,
          "a lang with a space: %d %s", err.code, err.message);
    CHECK(tca_module_new_lang("ok", "", NULL, NULL, NULL, NULL, &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT,
          "an empty lang: %d", err.code);
    CHECK(tca_module_new_lang("ok", bad, NULL, NULL, NULL, NULL, &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT,
          "a bad UTF-8 lang: %d", err.code);
    tca_module *lm = tca_module_new_lang("langok", NULL, "tcp/127.0.0.1:9", NULL, NULL, NULL, &err);
    CHECK(lm != NULL && err.code == TCA_OK, "a NULL lang is \"c\": %s", err.message);
    tca_module_free(lm);
    CHECK(tca_task_node(NULL, 1, NULL, &err) == TCA_E_INVALID_ARGUMENT && strstr(err.message, "doc") != NULL,
          "tca_task_node without a doc: %d %s", err.code, err.message);
    tca_module *nul_err = tca_module_new(NULL, NULL, NULL, NULL, NULL, NULL); /* must not crash */
    CHECK(nul_err == NULL, "NULL name with NULL err");
    tca_module *m = tca_module_new("argcheck", "tcp/127.0.0.1:9", NULL, NULL, NULL, &err);
    CHECK(m != NULL && err.code == TCA_OK, "a module: %s", err.message);
    CHECK(strcmp(tca_module_name(m), "argcheck") == 0, "name");
    CHECK(strcmp(tca_module_name(NULL), "") == 0, "name of NULL");
    CHECK(tca_module_handle(m, "x", 99, NULL, NULL, handler_noop, NULL, &err) == TCA_E_INVALID_ARGUMENT,
          "unknown class");
    CHECK(tca_module_handle(m, "x", TCA_QUERY, NULL, NULL, NULL, NULL, &err) == TCA_E_INVALID_ARGUMENT, "NULL callback");
    CHECK(tca_module_handle(m, NULL, TCA_QUERY, NULL, NULL, handler_noop, NULL, &err) == TCA_E_INVALID_ARGUMENT,
          "NULL message name");
    CHECK(tca_module_handle(m, bad, TCA_QUERY, NULL, NULL, handler_noop, NULL, &err) == TCA_E_INVALID_ARGUMENT,
          "bad UTF-8 message name");
    CHECK(tca_module_handle_on(m, bad, "x", TCA_QUERY, NULL, NULL, 0, handler_noop, NULL, &err) ==
              TCA_E_INVALID_ARGUMENT && strstr(err.message, "resource") != NULL,
          "bad UTF-8 resource name: %s", err.message);
    CHECK(tca_module_handle(m, "x", TCA_QUERY, "{int", NULL, handler_noop, NULL, &err) == TCA_E_FORMAT,
          "a bad format: %d %s", err.code, err.message);
    CHECK(tca_module_handle(NULL, "x", TCA_QUERY, NULL, NULL, handler_noop, NULL, &err) == TCA_E_INVALID_ARGUMENT,
          "NULL module");
    CHECK(tca_module_define_format(m, "P", NULL, &err) == TCA_E_INVALID_ARGUMENT, "NULL format text");
    CHECK(tca_module_resource(m, NULL, 2, &err) == TCA_E_INVALID_ARGUMENT, "NULL resource");
    /* sending: bad arguments first, then not connected */
    tca_value *reply = (tca_value *)&err; /* garbage: must be set to NULL */
    CHECK(tca_query(m, NULL, NULL, 1.0, &reply, &err) == TCA_E_INVALID_ARGUMENT && reply == NULL, "NULL query name");
    CHECK(tca_query(NULL, "x", NULL, 1.0, &reply, &err) == TCA_E_INVALID_ARGUMENT, "NULL module query");
    CHECK(tca_query(m, bad, NULL, 1.0, &reply, &err) == TCA_E_INVALID_ARGUMENT, "bad UTF-8 query name");
    tca_value *nan = tca_value_new_double(NAN);
    CHECK(tca_query(m, "x", nan, 1.0, &reply, &err) == TCA_E_INVALID_ARGUMENT, "NaN data: %d", err.code);
    CHECK(tca_bb_set(m, "k.x", nan, NULL, &err) == TCA_E_INVALID_ARGUMENT, "NaN fact: %d", err.code);
    CHECK(tca_inform(m, "x", nan, &err) == TCA_E_INVALID_ARGUMENT, "NaN inform");
    tca_value_free(nan);
    CHECK(tca_query(m, "x", NULL, 1.0, NULL, &err) == TCA_E_NOT_CONNECTED, "not connected: %d %s", err.code,
          err.message);
    CHECK(strcmp(err.kind, "not_connected") == 0 && strcmp(err.module, "argcheck") == 0, "kind %s module %s", err.kind,
          err.module);
    CHECK(tca_bb_get(m, NULL, &reply, &err) == TCA_E_INVALID_ARGUMENT, "NULL key");
    CHECK(tca_bb_get(m, bad, &reply, &err) == TCA_E_INVALID_ARGUMENT, "bad UTF-8 key");
    CHECK(tca_bb_constrain(m, NULL, NULL, &err) == TCA_E_INVALID_ARGUMENT, "NULL expr");
    CHECK(tca_bb_bounds(m, NULL, NULL, NULL, NULL, NULL, &err) == TCA_E_INVALID_ARGUMENT, "NULL bounds key");
    CHECK(tca_expand_goal(m, NULL, NULL, -1, NULL, &err) == TCA_E_INVALID_ARGUMENT, "NULL goal");
    CHECK(tca_module_raw_queryable(m, "bench/raw", NULL, NULL, &err) == TCA_E_INVALID_ARGUMENT, "NULL raw callback");
    tca_module_stop(NULL);
    tca_module_close(NULL);
    tca_module_free(NULL);
    tca_module_free(m);

    /* values */
    CHECK(tca_value_new_string(NULL) == NULL, "NULL string");
    CHECK(tca_value_new_string(bad) == NULL, "bad UTF-8 string");
    CHECK(tca_value_new_string_n(NULL, 3) == NULL, "NULL string_n");
    tca_value *s = tca_value_new_string_n("a\0b", 3);
    size_t len = 0;
    CHECK(s && tca_value_as_string(s, &len) && len == 3, "string with NUL");
    tca_value *arr = tca_value_new_array(), *st = tca_value_new_struct();
    CHECK(tca_value_struct_set(arr, "x", tca_value_new_int(1)) == TCA_E_INVALID_ARGUMENT, "struct_set on an array");
    CHECK(tca_value_array_push(st, tca_value_new_int(1)) == TCA_E_INVALID_ARGUMENT, "push onto a struct");
    CHECK(tca_value_array_push(s, tca_value_new_int(1)) == TCA_E_INVALID_ARGUMENT, "push onto a string");
    CHECK(tca_value_struct_set(st, NULL, tca_value_new_int(1)) == TCA_E_INVALID_ARGUMENT, "NULL field name");
    CHECK(tca_value_struct_set(st, bad, tca_value_new_int(1)) == TCA_E_INVALID_ARGUMENT, "bad UTF-8 field name");
    CHECK(tca_value_struct_set(NULL, "x", tca_value_new_int(1)) == TCA_E_INVALID_ARGUMENT, "NULL struct");
    CHECK(tca_value_struct_set(st, "x", NULL) == TCA_E_INVALID_ARGUMENT, "NULL item");
    CHECK(tca_value_array_push(NULL, NULL) == TCA_E_INVALID_ARGUMENT, "NULL array");
    CHECK(tca_value_struct_set(st, "a", tca_value_new_int(-3)) == TCA_OK, "set a");
    CHECK(tca_value_struct_set(st, "b", s) == TCA_OK, "set b");
    CHECK(tca_value_struct_set(st, "a", tca_value_new_double(2.5)) == TCA_OK, "replace a");
    CHECK(tca_value_array_push(arr, st) == TCA_OK, "push a struct");
    CHECK(tca_value_array_push(arr, tca_value_new_uint(UINT64_MAX)) == TCA_OK, "push a uint");
    char *j = tca_value_to_json(arr);
    CHECK(j && strcmp(j, "[{\"a\":2.5,\"b\":\"a\\u0000b\"},18446744073709551615]") == 0, "json %s", j ? j : "NULL");
    tca_string_free(j);
    const tca_value *first = tca_value_at(arr, 0);
    CHECK(tca_value_type(first) == TCA_STRUCT && tca_value_len(first) == 2, "struct inside");
    CHECK(strcmp(tca_value_field_name(first, 1), "b") == 0, "field order");
    CHECK(tca_value_field_name(first, 2) == NULL && tca_value_at(first, 2) == NULL, "out of range");
    CHECK(tca_value_get(first, NULL) == NULL && tca_value_get(arr, "a") == NULL, "get on wrong things");
    int64_t i64;
    double d;
    uint64_t u64;
    CHECK(!tca_value_as_int(tca_value_get(first, "b"), &i64), "string as int");
    CHECK(!tca_value_as_int(tca_value_get(first, "a"), &i64), "2.5 as int");
    CHECK(tca_value_as_double(tca_value_get(first, "a"), &d) && d == 2.5, "2.5 as double");
    CHECK(tca_value_as_uint(tca_value_at(arr, 1), &u64) && u64 == UINT64_MAX, "uint");
    CHECK(!tca_value_as_int(tca_value_at(arr, 1), &i64), "uint64 max is no int64");
    CHECK(tca_value_type(NULL) == TCA_NULL && tca_value_len(NULL) == 0 && tca_value_at(NULL, 0) == NULL, "NULL reads");
    CHECK(tca_value_to_json(NULL) == NULL, "NULL to json");
    tca_value *c = tca_value_clone(arr);
    tca_value_free(arr);
    CHECK(tca_value_len(c) == 2, "clone outlives its source");
    tca_value_free(c);
    tca_value *nan2 = tca_value_new_double(NAN), *nan3 = tca_value_clone(nan2);
    CHECK(nan3 && tca_value_as_double(nan3, &d) && isnan(d), "a NaN clones (it only fails when sent)");
    tca_value_free(nan2);
    tca_value_free(nan3);
    CHECK(tca_value_from_json(NULL, &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT, "NULL json");
    CHECK(tca_value_from_json("{bad", &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT, "bad json");
    CHECK(tca_value_from_json(bad, &err) == NULL && err.code == TCA_E_INVALID_ARGUMENT, "bad UTF-8 json");
    CHECK(tca_value_from_json("{bad", NULL) == NULL, "NULL err");

    /* numeric arrays: contiguous reads, exact conversions */
    double xs[4] = {1.0, 2.0, -3.0, 4.0};
    tca_value *dv = tca_value_new_doubles(xs, 4);
    const double *dp = tca_value_doubles(dv, &len);
    CHECK(dp && len == 4 && dp[2] == -3.0, "doubles");
    const int32_t *ip = tca_value_int32s(dv, &len);
    CHECK(ip && len == 4 && ip[3] == 4, "integral doubles as int32");
    CHECK(tca_value_uint8s(dv, &len) == NULL && len == 0, "-3 is no uint8");
    CHECK(tca_value_array_push(dv, tca_value_new_string("x")) == TCA_OK, "push a string onto numbers");
    CHECK(tca_value_doubles(dv, &len) == NULL && len == 0 && tca_value_len(dv) == 5, "no longer numbers");
    tca_value_free(dv);
    CHECK(tca_value_new_doubles(NULL, 2) == NULL, "NULL data");
    tca_value *empty = tca_value_new_int16s(NULL, 0);
    CHECK(empty && tca_value_len(empty) == 0 && tca_value_type(empty) == TCA_ARRAY, "empty array");
    tca_value_free(empty);
    CHECK(tca_value_doubles(NULL, &len) == NULL && len == 0, "NULL doubles");
    CHECK(tca_value_doubles(NULL, NULL) == NULL, "NULL len");

    /* formats */
    tca_formats *f = tca_formats_new();
    CHECK(tca_formats_define(f, "P", "{x: double, y: double}", &err) == TCA_OK, "define");
    CHECK(tca_formats_define(NULL, "P", "int", &err) == TCA_E_INVALID_ARGUMENT, "NULL formats");
    CHECK(tca_formats_define(f, "Q", "{x: ", &err) == TCA_E_FORMAT, "bad format");
    uint8_t *bytes = (uint8_t *)&err;
    tca_value *str = tca_value_new_string("seven");
    CHECK(tca_formats_encode(f, "int", str, &bytes, &len, &err) == TCA_E_DATA && bytes == NULL, "a string as int");
    CHECK(strcmp(err.kind, "data_error") == 0, "kind %s", err.kind);
    tca_value_free(str);
    CHECK(tca_formats_encode(f, "int", NULL, NULL, &len, &err) == TCA_E_INVALID_ARGUMENT, "NULL bytes");
    CHECK(tca_formats_encode(f, bad, NULL, &bytes, &len, &err) == TCA_E_INVALID_ARGUMENT, "bad UTF-8 format");
    tca_value *out = NULL;
    CHECK(tca_formats_decode(f, "int", NULL, 4, &out, &err) == TCA_E_INVALID_ARGUMENT, "NULL bytes, len 4");
    CHECK(tca_formats_decode(f, "P", (const uint8_t *)"abc", 3, &out, &err) == TCA_E_DATA && out == NULL, "short");
    tca_value *p = tca_value_from_json("{\"x\": 1.5, \"y\": -2}", &err);
    CHECK(tca_formats_encode(f, "P", p, &bytes, &len, &err) == TCA_OK && len == 16, "encode P: %s", err.message);
    CHECK(tca_formats_decode(f, "P", bytes, len, &out, &err) == TCA_OK, "decode P");
    CHECK(tca_value_as_double(tca_value_get(out, "y"), &d) && d == -2.0, "y");
    tca_bytes_free(bytes, len);
    tca_value_free(out);
    tca_value_free(p);
    tca_formats_free(f);
    tca_formats_free(NULL);
    tca_value_free(NULL);
    tca_string_free(NULL);
    tca_bytes_free(NULL, 0);
    CHECK(strcmp(tca_code_name(TCA_E_NOT_FOUND), "not_found") == 0, "code name");
    CHECK(strcmp(tca_code_name(9999), "other") == 0, "unknown code name");
    tca_error_clear(NULL);
    printf("args: %d failures\n", failures);
    return failures == 0 ? 0 : 1;
}

/* ----------------------------------------------------------------------------- client */

static const char *code_const(int code) {
    switch (code) {
    case TCA_OK: return "TCA_OK";
    case TCA_E_TIMEOUT: return "TCA_E_TIMEOUT";
    case TCA_E_NOT_FOUND: return "TCA_E_NOT_FOUND";
    case TCA_E_MODULE_DIED: return "TCA_E_MODULE_DIED";
    case TCA_E_INCONSISTENT: return "TCA_E_INCONSISTENT";
    case TCA_E_REFUSED: return "TCA_E_REFUSED";
    case TCA_E_BAD_DATA: return "TCA_E_BAD_DATA";
    case TCA_E_NOT_CONNECTED: return "TCA_E_NOT_CONNECTED";
    case TCA_E_UNKNOWN_MESSAGE: return "TCA_E_UNKNOWN_MESSAGE";
    case TCA_E_NO_HANDLER: return "TCA_E_NO_HANDLER";
    case TCA_E_BAD_REQUEST: return "TCA_E_BAD_REQUEST";
    case TCA_E_HANDLER_FAILED: return "TCA_E_HANDLER_FAILED";
    case TCA_E_DENIED: return "TCA_E_DENIED";
    case TCA_E_PARSE_ERROR: return "TCA_E_PARSE_ERROR";
    case TCA_E_BLACKBOARD: return "TCA_E_BLACKBOARD";
    case TCA_E_TASK_FAILED: return "TCA_E_TASK_FAILED";
    case TCA_E_FORMAT: return "TCA_E_FORMAT";
    case TCA_E_DATA: return "TCA_E_DATA";
    case TCA_E_ZENOH: return "TCA_E_ZENOH";
    case TCA_E_INVALID_ARGUMENT: return "TCA_E_INVALID_ARGUMENT";
    case TCA_E_INTERNAL: return "TCA_E_INTERNAL";
    case TCA_E_OTHER: return "TCA_E_OTHER";
    default: return "?";
    }
}

/* Print a result object (built with the value API itself) as one JSON line; frees it. */
static void emit(tca_value *r) {
    char *j = tca_value_to_json(r);
    printf("%s\n", j ? j : "{\"ok\": false, \"message\": \"unprintable result\"}");
    fflush(stdout);
    tca_string_free(j);
    tca_value_free(r);
}

static tca_value *result(int ok) {
    tca_value *r = tca_value_new_struct();
    tca_value_struct_set(r, "ok", tca_value_new_bool(ok));
    return r;
}

static void emit_error(const tca_error *e) {
    tca_value *r = result(0);
    tca_value_struct_set(r, "code", tca_value_new_int(e->code));
    tca_value_struct_set(r, "const", tca_value_new_string(code_const(e->code)));
    tca_value_struct_set(r, "code_name", tca_value_new_string(tca_code_name(e->code)));
    tca_value_struct_set(r, "kind", tca_value_new_string(e->kind));
    tca_value_struct_set(r, "msg", tca_value_new_string(e->msg));
    tca_value_struct_set(r, "module", tca_value_new_string(e->module));
    tca_value_struct_set(r, "message", tca_value_new_string(e->message));
    emit(r);
}

/* Parse a JSON argument; NULL (after printing the error) if it is not JSON. */
static tca_value *arg_json(const char *text, int *bad) {
    tca_error err;
    *bad = 0;
    if (text == NULL || *text == 0) {
        return NULL;
    }
    tca_value *v = tca_value_from_json(text, &err);
    if (v == NULL) {
        *bad = 1;
        emit_error(&err);
    }
    return v;
}

static int run_client(const char *name) {
    tca_error err;
    tca_module *m = tca_module_new(name, NULL, NULL, NULL, NULL, &err);
    if (m == NULL || tca_module_connect(m, &err) != TCA_OK) {
        fprintf(stderr, "capi_check: %s\n", err.message);
        tca_module_free(m);
        return 1;
    }
    printf("{\"ok\":true,\"ready\":\"%s\"}\n", tca_module_name(m));
    fflush(stdout);
    char line[65536];
    while (fgets(line, sizeof line, stdin)) {
        line[strcspn(line, "\r\n")] = 0;
        char *f[4] = {NULL, NULL, NULL, NULL};
        int nf = 0;
        for (char *p = line; p && nf < 4;) {
            f[nf++] = p;
            p = strchr(p, '\t');
            if (p) *p++ = 0;
        }
        const char *op = f[0] ? f[0] : "";
        int bad = 0;
        if (strcmp(op, "quit") == 0) {
            emit(result(1));
            break;
        } else if (strcmp(op, "query") == 0) {
            tca_value *data = arg_json(f[2], &bad), *reply = NULL;
            if (!bad) {
                double t = f[3] ? atof(f[3]) : 0.0;
                if (tca_query(m, f[1], data, t, &reply, &err) == TCA_OK) {
                    tca_value *r = result(1);
                    tca_value_struct_set(r, "reply", reply ? reply : tca_value_new_null());
                    emit(r);
                } else {
                    emit_error(&err);
                }
            }
            tca_value_free(data);
        } else if (strcmp(op, "inform") == 0 || strcmp(op, "broadcast") == 0) {
            tca_value *data = arg_json(f[2], &bad);
            if (!bad) {
                tca_code rc = op[0] == 'i' ? tca_inform(m, f[1], data, &err) : tca_broadcast(m, f[1], data, &err);
                if (rc == TCA_OK) emit(result(1));
                else emit_error(&err);
            }
            tca_value_free(data);
        } else if (strcmp(op, "goal") == 0 || strcmp(op, "command") == 0) {
            tca_value *data = arg_json(f[2], &bad);
            if (!bad) {
                uint64_t node = 0;
                tca_code rc = op[0] == 'g' ? tca_expand_goal(m, f[1], data, 0, &node, &err)
                                           : tca_execute_command(m, f[1], data, 0, &node, &err);
                if (rc == TCA_OK) {
                    tca_value *r = result(1);
                    tca_value_struct_set(r, "node", tca_value_new_uint(node));
                    emit(r);
                } else {
                    emit_error(&err);
                }
            }
            tca_value_free(data);
        } else if (strcmp(op, "wait") == 0 && f[1]) {
            tca_value *doc = NULL;
            if (tca_task_wait(m, strtoull(f[1], NULL, 10), f[2] ? atof(f[2]) : 10.0, &doc, &err) == TCA_OK) {
                tca_value *r = result(1);
                tca_value_struct_set(r, "doc", doc);
                emit(r);
            } else {
                emit_error(&err);
            }
        } else if (strcmp(op, "node") == 0 && f[1]) {
            tca_value *doc = NULL;
            if (tca_task_node(m, strtoull(f[1], NULL, 10), &doc, &err) == TCA_OK) {
                tca_value *r = result(1);
                tca_value_struct_set(r, "doc", doc);
                emit(r);
            } else {
                emit_error(&err);
            }
        } else if (strcmp(op, "bb_get") == 0) {
            tca_value *fact = NULL;
            if (tca_bb_get(m, f[1], &fact, &err) == TCA_OK) {
                tca_value *r = result(1);
                tca_value_struct_set(r, "fact", fact);
                emit(r);
            } else {
                emit_error(&err);
            }
        } else if (strcmp(op, "bb_set") == 0) {
            tca_value *data = arg_json(f[2], &bad), *fact = NULL;
            if (!bad) {
                if (tca_bb_set(m, f[1], data, &fact, &err) == TCA_OK) {
                    tca_value *r = result(1);
                    tca_value_struct_set(r, "fact", fact);
                    emit(r);
                } else {
                    emit_error(&err);
                }
            }
            tca_value_free(data);
        } else if (strcmp(op, "bb_constrain") == 0) {
            char *id = NULL;
            if (tca_bb_constrain(m, f[1], &id, &err) == TCA_OK) {
                tca_value *r = result(1);
                tca_value_struct_set(r, "id", tca_value_new_string(id));
                tca_string_free(id);
                emit(r);
            } else {
                emit_error(&err);
            }
        } else if (strcmp(op, "bb_retract") == 0 || strcmp(op, "bb_delete") == 0) {
            tca_code rc = op[3] == 'r' ? tca_bb_retract(m, f[1], &err) : tca_bb_delete(m, f[1], &err);
            if (rc == TCA_OK) emit(result(1));
            else emit_error(&err);
        } else if (strcmp(op, "bb_bounds") == 0) {
            double lo = 0, hi = 0;
            bool has_lo = false, has_hi = false;
            if (tca_bb_bounds(m, f[1], &lo, &hi, &has_lo, &has_hi, &err) == TCA_OK) {
                tca_value *r = result(1);
                tca_value_struct_set(r, "lo", has_lo ? tca_value_new_double(lo) : tca_value_new_null());
                tca_value_struct_set(r, "hi", has_hi ? tca_value_new_double(hi) : tca_value_new_null());
                emit(r);
            } else {
                emit_error(&err);
            }
        } else {
            tca_value *r = result(0);
            tca_value_struct_set(r, "message", tca_value_new_string("unknown command"));
            emit(r);
        }
    }
    tca_module_free(m);
    return 0;
}

int main(int argc, char **argv) {
    if (argc >= 3 && strcmp(argv[1], "vectors") == 0) {
        return run_vectors(argv[2]);
    }
    if (argc >= 2 && strcmp(argv[1], "args") == 0) {
        return run_args();
    }
    if (argc >= 2 && strcmp(argv[1], "client") == 0) {
        return run_client(argc >= 3 ? argv[2] : "cclient");
    }
    fprintf(stderr, "usage: capi_check vectors PATH | args | client [NAME]\n");
    return 2;
}
