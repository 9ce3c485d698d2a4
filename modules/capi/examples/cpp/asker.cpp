// A C++17 tca client: asks other modules (whatever language they are written in) and
// the blackboard, and prints one JSON line per check on stdout (tests/test_cpp.py reads them).
//
//   asker [ENDPOINT]      (default: $TCA_CENTRAL, else tcp/127.0.0.1:7447)
//   asker --values        only the checks of the value API (no central)
//   asker ENDPOINT --ask MSG JSON TIMEOUT   one query; prints the reply or the exception caught
//
// It expects the Python test module `adder` (add, slow, boom, note) and the Rust `battery`
// (battery.level); with ASKER_RANGER=1 also the C++ range_sensor (range, scan, range.ask,
// range.survey, range.calibrate).
// Exit 0 when every check passed, 1 otherwise.
#include <tca.hpp>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <string>
#include <thread>
#include <vector>

namespace {

int failures = 0;

// The text inside a JSON string (control characters dropped).
std::string escaped(const std::string& text) {
    std::string d;
    for (char c : text) {
        if (c == '"' || c == '\\') d += '\\';
        if (static_cast<unsigned char>(c) >= 0x20) d += c;
    }
    return d;
}

void check(const char* what, bool ok, const std::string& detail = "") {
    std::printf("{\"check\": \"%s\", \"ok\": %s, \"detail\": \"%s\"}\n", what, ok ? "true" : "false",
                escaped(detail).c_str());
    std::fflush(stdout);
    if (!ok) ++failures;
}

// Run f, expecting it to throw E; check that the message mentions `needle`.
template <class E, class F>
void expect_throw(const char* what, F&& f, const std::string& needle = "") {
    try {
        f();
        check(what, false, "no exception");
    } catch (const E& e) {
        const std::string msg = e.what();
        check(what, needle.empty() || msg.find(needle) != std::string::npos,
              std::string(e.kind()) + ": " + msg);
    } catch (const std::exception& e) {  // another tca::Error (or anything else)
        const auto* te = dynamic_cast<const tca::Error*>(&e);
        check(what, false, std::string("wrong kind ") + (te ? te->kind() : "not a tca::Error") + ": " + e.what());
    }
}

// The value API alone: builders, readers, spans, ownership, the codec.
void value_checks() {
    tca::Value p{{"x", 3.0}, {"y", 4}, {"name", "p1"}, {"ok", true}, {"none", nullptr}};
    check("value struct", p.is_object() && p.size() == 5 && p["x"].as<double>() == 3.0 &&
                              p["y"].as<int>() == 4 && p["y"].as<double>() == 4.0 && p["name"].as<std::string>() == "p1" &&
                              p["ok"].as<bool>() && p["none"].is_null() && p.key(2) == "name",
          p.to_json());
    check("value json", p.to_json() == R"({"x":3.0,"y":4,"name":"p1","ok":true,"none":null})", p.to_json());

    tca::Value c = p.clone();
    c.set("x", 5.0);
    check("value clone is deep", p["x"].as<double>() == 3.0 && c["x"].as<double>() == 5.0);
    tca::Value moved = std::move(c);
    check("value move", moved["x"].as<double>() == 5.0);

    tca::Value arr = tca::Value::array({1, "two", 3.5, tca::Value::object({{"k", 1}})});
    arr.push(tca::Value::array());
    check("value array", arr.size() == 5 && arr[0].as<int>() == 1 && arr[1].as<std::string_view>() == "two" &&
                             arr[3]["k"].as<int>() == 1 && arr[4].is_array() && arr[4].empty(),
          arr.to_json());

    std::vector<double> xs{0.5, 1.5, 2.0};
    tca::Value nums(xs);  // one contiguous array (copied once)
    auto s1 = nums.as_span<double>();
    auto s2 = nums.as_span<double>();
    check("span of doubles", s1.size() == 3 && s1[2] == 2.0 && s1.data() == s2.data() && s1.data() != xs.data());
    check("span element reads", nums[1].as<double>() == 1.5 && nums.to_vector<double>() == xs);
    std::vector<std::int32_t> is{1, -2, 3};
    tca::Value ints{{"v", is}};
    check("int32 span", ints["v"].as_span<std::int32_t>().size() == 3 && ints["v"].as_span<std::int32_t>()[1] == -2 &&
                            ints["v"].to_vector<double>() == std::vector<double>{1.0, -2.0, 3.0});
    expect_throw<tca::InvalidArgument>("span of fractions as ints", [&] { nums.as_span<std::int64_t>(); });

    expect_throw<tca::InvalidArgument>("wrong type", [&] { p["name"].as<double>(); }, "expected a number");
    expect_throw<tca::InvalidArgument>("missing field", [&] { p["nosuch"]; }, "no field 'nosuch'");
    expect_throw<tca::InvalidArgument>("index out of range", [&] { arr[9]; }, "out of range");
    expect_throw<tca::InvalidArgument>("int out of range", [&] { tca::Value(300).as<std::int8_t>(); });
    check("as_or", p["name"].as_or<double>(-1.0) == -1.0 && p["x"].as_or<double>(-1.0) == 3.0);
    check("big unsigned", tca::Value(std::uint64_t{18446744073709551615u}).as<std::uint64_t>() == 18446744073709551615u);

    tca::Value j = tca::Value::from_json(R"({"a": [1, 2, 3], "b": {"c": "d"}})");
    check("from_json", j["a"].to_vector<int>() == std::vector<int>{1, 2, 3} && j["b"]["c"].as<std::string>() == "d");
    expect_throw<tca::Error>("bad json", [] { tca::Value::from_json("{nope"); });

    tca::Formats f;
    f.define("Scan", "{n: int, ranges: <double:n>}");
    tca::Value scan{{"n", 3}, {"ranges", tca::span<const double>(xs)}};
    std::vector<std::uint8_t> bytes = f.encode("Scan", scan);
    tca::Value back = f.decode("Scan", bytes);
    check("codec round trip", back == scan && back["ranges"].as_span<double>()[1] == 1.5,
          back.to_json() + " from " + std::to_string(bytes.size()) + " bytes");
    expect_throw<tca::DataError>("codec refuses a misfit", [&] { f.encode("Scan", tca::Value{{"n", "three"}, {"ranges", xs}}); });
    expect_throw<tca::FormatError>("codec refuses a bad format", [&] { f.define("Bad", "{x: double"); });
}

}  // namespace

// asker ENDPOINT --ask MSG JSON TIMEOUT: one query; prints one JSON line, the reply or what was caught.
int ask_once(const char* endpoint, const char* msg, const char* json, double timeout) {
    try {
        tca::Options opts;
        opts.endpoint = endpoint;
        tca::Module m("cpp-waiter", opts);
        m.connect();
        std::printf("{\"asking\": \"%s\"}\n", escaped(msg).c_str());
        std::fflush(stdout);
        try {
            tca::Value reply = m.query(msg, tca::Value::from_json(json), timeout);
            std::printf("{\"reply\": %s}\n", reply.to_json().c_str());
        } catch (const tca::ModuleDied& e) {
            std::printf("{\"caught\": \"ModuleDied\", \"kind\": \"%s\", \"module\": \"%s\", \"msg\": \"%s\"}\n",
                        e.kind(), escaped(e.module()).c_str(), escaped(e.msg()).c_str());
        } catch (const tca::MessageError& e) {
            std::printf("{\"caught\": \"MessageError\", \"kind\": \"%s\", \"message\": \"%s\"}\n", e.kind(),
                        escaped(e.what()).c_str());
        }
        std::fflush(stdout);
        return 0;
    } catch (const tca::Error& e) {
        std::printf("{\"caught\": \"Error\", \"kind\": \"%s\", \"message\": \"%s\"}\n", e.kind(),
                    escaped(e.what()).c_str());
        return 1;
    }
}

int main(int argc, char** argv) {
    if (argc == 6 && std::strcmp(argv[2], "--ask") == 0) return ask_once(argv[1], argv[3], argv[4], std::atof(argv[5]));
    value_checks();
    if (argc > 1 && std::strcmp(argv[1], "--values") == 0) {
        std::printf("{\"done\": true, \"failures\": %d}\n", failures);
        return failures == 0 ? 0 : 1;
    }
    try {
        tca::Options opts;
        if (argc > 1) opts.endpoint = argv[1];
        tca::Module m("cpp-asker", opts);
        m.connect();
        check("connected", m.connected(), m.address());

        // C++ -> Python
        tca::Value sum = m.query("add", {{"a", 2}, {"b", 40}});
        check("python add", sum.as<std::int64_t>() == 42, std::to_string(sum.as<std::int64_t>()));
        expect_throw<tca::HandlerFailed>("python boom is handler_failed",
                                         [&] { m.query("boom", "x"); }, "cannot handle");
        expect_throw<tca::UnknownMessage>("unknown message", [&] { m.query("nosuch.message"); });
        // the data is encoded by the message's format before it is sent: a misfit is data_error here
        expect_throw<tca::DataError>("data that does not fit the format",
                                     [&] { m.query("add", tca::Value{{"a", "two"}, {"b", 1}}); }, "expected an integer");
        expect_throw<tca::Timeout>("python slow times out", [&] { m.query("slow", 1.0, 0.2); });
        m.inform("note", tca::Value("from c++"));

        // C++ -> Rust
        tca::Value level = m.query("battery.level", tca::Value(), 5.0);
        check("rust battery.level", std::fabs(level.as<double>() - 1.0) < 1e-12, std::to_string(level.as<double>()));

        // C++ -> C++ (through central), arrays both ways
        if (const char* r = std::getenv("ASKER_RANGER"); r && std::string(r) == "1") {
            double d = m.query("range", {{"x", 3.0}, {"y", 4.0}}).as<double>();
            check("c++ range", d == 5.0, std::to_string(d));
            // one Module used from several threads at once
            std::atomic<int> good{0};
            std::vector<std::thread> threads;
            for (int t = 1; t <= 4; ++t)
                threads.emplace_back([&m, &good, t] {
                    for (int i = 0; i < 10; ++i) {
                        try {
                            if (m.query("range", {{"x", 3.0 * t}, {"y", 4.0 * t}}).as<double>() == 5.0 * t) ++good;
                        } catch (const tca::Error& e) {
                            std::fprintf(stderr, "asker: thread %d: %s\n", t, e.what());
                        }
                    }
                });
            for (auto& th : threads) th.join();
            check("c++ queries from 4 threads", good == 40, std::to_string(good.load()));
            tca::Value scan = m.query("scan", {{"n", 4}});
            auto ranges = scan["ranges"].as_span<double>();
            check("c++ scan span", ranges.size() == 4 && ranges[0] == 1.0 && ranges[3] == 4.0,
                  std::to_string(ranges.size()));
            std::vector<double> xs{0.5, 1.5, 2.0};
            double s = m.query("scan.sum", {{"n", 3}, {"ranges", tca::span<const double>(xs)}}).as<double>();
            check("c++ scan.sum", s == 4.0, std::to_string(s));
            expect_throw<tca::HandlerFailed>("c++ handler that throws",
                                             [&] { m.query("range.fail", "wall"); }, "cannot range wall");
            // C++ -> C++ -> Rust, and a nested error keeps its kind on the way back
            double lv = m.query("range.ask", {{"msg", "battery.level"}, {"data", "null"}, {"timeout", 5.0}}).as<double>();
            check("c++ relays to rust", lv == 1.0, std::to_string(lv));
            expect_throw<tca::Timeout>("c++ handler passes a nested timeout on", [&] {
                m.query("range.ask", {{"msg", "slow"}, {"data", "1.0"}, {"timeout", 0.2}}, 5.0);
            });
            m.broadcast("range.beacon", "from c++");
            const auto until = std::chrono::steady_clock::now() + std::chrono::seconds(5);
            int beacons = 0;
            while ((beacons = m.query("range.beacons").as<int>()) < 1 && std::chrono::steady_clock::now() < until)
                std::this_thread::sleep_for(std::chrono::milliseconds(20));
            check("c++ broadcast reached c++", beacons == 1, std::to_string(beacons));
            check("c++ sees the sender", m.query("range.whoami").as<std::string>() == "cpp-asker");
            // tasks: a C++ goal expanding into C++ commands; a command failing on purpose
            std::uint64_t survey = m.expand_goal("range.survey", 0.5, tca::Module::new_tree);
            tca::Value done = m.wait(survey, 10.0);
            check("c++ goal achieved", done["state"].as<std::string>() == "achieved" &&
                                           m.bb().get("ranger.offset").as<double>() == 0.25,
                  done.to_json().substr(0, 300));
            std::uint64_t bad = m.execute_command("range.calibrate", -2.0, tca::Module::new_tree);
            expect_throw<tca::TaskFailed>("c++ command fails on purpose", [&] { m.wait(bad, 10.0); },
                                          "negative offset");
            try {  // ... with the data its handler attached, also in the node's document
                m.wait(bad, 10.0);
                check("c++ failure carries data", false, "no TaskFailed");
            } catch (const tca::TaskFailed& e) {
                const tca::View data(e.data());
                const tca::Value node = m.node(bad);
                check("c++ failure carries data",
                      e.data() != nullptr && data["offset"].as<double>() == -2.0 &&
                          node["failure"]["data"]["offset"].as<double>() == -2.0 &&
                          node["state"].as<std::string>() == "failed",
                      node.to_json().substr(0, 300));
            }
        }

        // The blackboard: set, get, constrain, bounds, a refused write
        tca::Fact written = m.bb().set("asker.speed", 0.3);
        check("bb set", written.key == "asker.speed" && written.writer == "cpp-asker" && written.version >= 1,
              written.writer + " v" + std::to_string(written.version));
        check("bb get", m.bb().get("asker.speed").as<double>() == 0.3);
        tca::Value found = m.bb().request("query", {{"pattern", "asker.**"}});
        check("bb request", found.is_array() && found.size() == 1 && found[0]["key"].as<std::string>() == "asker.speed",
              found.to_json().substr(0, 300));
        std::string cid = m.bb().constrain("asker.speed <= 0.5");
        check("bb constrain id", !cid.empty(), cid);
        tca::Bounds pinned = m.bb().bounds("asker.speed");  // a fact pins its key
        check("bb bounds of a fact", pinned.lo == 0.3 && pinned.hi == 0.3,
              pinned.hi ? std::to_string(*pinned.hi) : std::string("none"));
        std::string tid = m.bb().constrain("asker.target <= 0.5");
        tca::Bounds b = m.bb().bounds("asker.target");
        check("bb bounds", b.hi.has_value() && *b.hi == 0.5 && !b.lo.has_value(),
              (b.lo ? std::to_string(*b.lo) : std::string("none")) + " .. " +
                  (b.hi ? std::to_string(*b.hi) : std::string("none")));
        m.bb().retract(tid);
        check("bb bounds after retract", !m.bb().bounds("asker.target").hi.has_value());
        expect_throw<tca::Inconsistent>("bb refused write", [&] { m.bb().set("asker.speed", 0.9); }, "asker.speed");
        check("bb unchanged", m.bb().get("asker.speed").as<double>() == 0.3);
        expect_throw<tca::ParseError>("bb bad expression", [&] { m.bb().constrain("asker.speed <= <= 1"); });
        m.bb().retract(cid);
        m.bb().set("asker.speed", 0.9);
        check("bb retracted", m.bb().get("asker.speed").as<double>() == 0.9);
        m.bb().erase("asker.speed");
        expect_throw<tca::NotFound>("bb missing key", [&] { m.bb().get("asker.speed"); });
        expect_throw<tca::BlackboardError>("bb errors are BlackboardErrors", [&] { m.bb().get("asker.nosuch"); });

        m.close();
        check("closed", !m.connected());
    } catch (const tca::Error& e) {
        check("no unexpected error", false, std::string(e.kind()) + ": " + e.what());
    }
    std::printf("{\"done\": true, \"failures\": %d}\n", failures);
    return failures == 0 ? 0 : 1;
}
